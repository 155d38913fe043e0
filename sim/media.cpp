#include "sim/media.hpp"

#include <algorithm>
#include <cstdio>
#include <filesystem>
#include <stdexcept>
#include <system_error>

#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>

namespace qualm::sim {
namespace {

cv::Mat to_bgr(const Rgb8Image& img) {
  cv::Mat rgb(img.height, img.width, CV_8UC3, const_cast<std::uint8_t*>(img.pixels.data()));
  cv::Mat bgr;
  cv::cvtColor(rgb, bgr, cv::COLOR_RGB2BGR);
  return bgr;
}

Rgb8Image from_bgr(const cv::Mat& bgr) {
  cv::Mat rgb;
  cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
  Rgb8Image out;
  out.width = rgb.cols;
  out.height = rgb.rows;
  out.pixels.assign(rgb.data, rgb.data + rgb.total() * 3);
  return out;
}

}  // namespace

Rgb8Image compose_frame(const Observation& obs, bool caption) {
  cv::Mat row;
  cv::hconcat(to_bgr(obs.agentview), to_bgr(obs.wrist), row);
  if (!caption) return from_bgr(row);
  int w = row.cols, h = row.rows;
  int band = std::max(16, h / 7);
  cv::Mat out(h + band, w, CV_8UC3, cv::Scalar(20, 20, 20));
  row.copyTo(out(cv::Rect(0, 0, w, h)));
  double scale = std::min(0.5, w / (11.0 * std::max<std::size_t>(20, obs.instruction.size())));
  cv::putText(out, obs.instruction, {3, h + band - 5}, cv::FONT_HERSHEY_SIMPLEX, scale,
              cv::Scalar(240, 240, 240), 1, cv::LINE_AA);
  return from_bgr(out);
}

void write_video(const std::string& path, const std::vector<Rgb8Image>& frames, double fps) {
  if (frames.empty()) throw std::runtime_error(path + ": no frames to write");
  bool mp4 = path.size() > 4 && path.substr(path.size() - 4) == ".mp4";
  if (mp4) {
    cv::VideoWriter vw(path, cv::VideoWriter::fourcc('m', 'p', '4', 'v'), fps,
                       cv::Size(frames[0].width, frames[0].height));
    if (!vw.isOpened()) throw std::runtime_error(path + ": cannot open video for writing");
    for (const auto& f : frames) vw.write(to_bgr(f));
    return;
  }
  std::error_code ec;
  std::filesystem::create_directories(path, ec);
  if (ec) throw std::runtime_error(path + ": cannot create the frame directory: " + ec.message());
  for (std::size_t i = 0; i < frames.size(); ++i) {
    char name[32];
    std::snprintf(name, sizeof(name), "/frame_%04zu.png", i);
    write_png(path + name, frames[i]);
  }
}

void write_png_strip(const std::string& path, const std::vector<Rgb8Image>& images) {
  if (images.empty()) throw std::runtime_error(path + ": no images");
  std::vector<cv::Mat> mats;
  for (const auto& i : images) mats.push_back(to_bgr(i));
  cv::Mat strip;
  cv::vconcat(mats, strip);
  if (!cv::imwrite(path, strip)) throw std::runtime_error(path + ": cannot write PNG");
}

void write_png(const std::string& path, const Rgb8Image& image) {
  if (!cv::imwrite(path, to_bgr(image))) throw std::runtime_error(path + ": cannot write PNG");
}

}  // namespace qualm::sim
