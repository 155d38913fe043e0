#include "replay/recording.hpp"

#include "replay/compare.hpp"

#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <map>

namespace qualm::replay {

using storage::Result;
using storage::Status;

Result<std::vector<storage::EpisodeRow>> select_episodes(storage::EpisodeReader& reader,
                                                         const Selection& selection) {
  std::vector<storage::EpisodeRow> rows;
  if (!selection.episode_ids.empty()) {
    for (const auto& id : selection.episode_ids) {
      auto d = reader.episode(id);
      if (!d.ok())
        return Status::Error("episode '" + id + "' is not in " + reader.database().path());
      rows.push_back(d.value().episode);
    }
    return rows;
  }
  storage::EpisodeFilter f = selection.filter;
  f.sort = "started_ns";
  f.descending = false;
  auto found = reader.episodes(f);
  if (!found.ok()) return found.status();
  for (auto& r : found.value()) {
    if (r.outcome == "running" && !selection.include_running && !f.outcome) continue;
    rows.push_back(std::move(r));
  }
  if (rows.empty()) {
    return Status::Error("no episode in " + reader.database().path() + " matches " +
                         filter_json(selection).dump() +
                         " (running episodes count only with --include-running; list them "
                         "with `qualm query episodes`)");
  }
  return rows;
}

nlohmann::json filter_json(const Selection& s) {
  nlohmann::json j = nlohmann::json::object();
  if (!s.episode_ids.empty()) {
    j["episode_id"] = s.episode_ids;
    return j;
  }
  const auto& f = s.filter;
  auto text = [&](const char* key, const std::optional<std::string>& v) {
    if (v) j[key] = *v;
  };
  text("robot", f.robot);
  text("suite", f.suite);
  text("shift", f.shift);
  text("model", f.model);
  if (f.outcome) {
    j["outcome"] = *f.outcome;
  } else if (!s.include_running) {
    j["outcome"] = "!running";
  }
  if (f.task) j["task"] = *f.task;
  if (f.min_score) j["min_score"] = *f.min_score;
  if (f.max_score) j["max_score"] = *f.max_score;
  if (f.alerted) j["alerted"] = *f.alerted;
  if (f.since_ns) j["since_ns"] = *f.since_ns;
  if (f.until_ns) j["until_ns"] = *f.until_ns;
  j["limit"] = f.limit;
  if (f.offset) j["offset"] = f.offset;
  return j;
}

std::vector<int> RecordedEpisode::steps_without_frames() const {
  std::vector<int> steps;
  for (const auto& q : queries) {
    if (q.agentview.empty() || q.wrist.empty()) steps.push_back(q.step);
  }
  return steps;
}

bool decode_png_rgb8(const std::vector<std::uint8_t>& png, std::vector<std::uint8_t>& rgb,
                     int& width, int& height) {
  if (png.empty()) return false;
  const cv::Mat bytes(1, int(png.size()), CV_8UC1, const_cast<std::uint8_t*>(png.data()));
  const cv::Mat bgr = cv::imdecode(bytes, cv::IMREAD_COLOR);
  if (bgr.empty() || bgr.type() != CV_8UC3) return false;
  cv::Mat out;
  cv::cvtColor(bgr, out, cv::COLOR_BGR2RGB);
  width = out.cols;
  height = out.rows;
  rgb.assign(out.data, out.data + std::size_t(width) * std::size_t(height) * 3);
  return true;
}

std::vector<std::uint8_t> encode_png_rgb8(const std::vector<std::uint8_t>& rgb, int width,
                                          int height) {
  cv::Mat view(height, width, CV_8UC3, const_cast<std::uint8_t*>(rgb.data()));
  cv::Mat bgr;
  cv::cvtColor(view, bgr, cv::COLOR_RGB2BGR);
  std::vector<std::uint8_t> png;
  cv::imencode(".png", bgr, png, {cv::IMWRITE_PNG_COMPRESSION, 3});
  return png;
}

Result<RecordedEpisode> load_episode(storage::EpisodeReader& reader, const storage::EpisodeRow& row,
                                     bool with_frames) {
  auto detail = reader.episode(row.episode_id);
  if (!detail.ok()) return detail.status();
  RecordedEpisode ep;
  ep.row = detail.value().episode;
  const std::string& id = ep.row.episode_id;
  try {
    auto& db = reader.database();
    // The recorded settings: the chunks say what the policy ran with.
    auto settings = db.prepare(
        "SELECT head, samples, sigma, model_id, coalesce(build_isa, ''), "
        "coalesce(cpu_model, ''), coalesce(model_threads, 0) FROM chunks WHERE episode_id = ?1 "
        "ORDER BY step LIMIT 1");
    settings.bind(1, id);
    ep.model_id = ep.row.model_id;
    if (settings.step()) {
      ep.head = settings.text(0);
      ep.K = int(settings.int64(1));
      ep.sigma = settings.real(2);
      if (!settings.text(3).empty()) ep.model_id = settings.text(3);
      ep.build_isa = settings.text(4);
      ep.cpu_model = settings.text(5);
      ep.model_threads = int(settings.int64(6));
    }
    auto crossed = [&](int m, int step) {
      ep.alerted[m] = true;
      ep.first_alert_step[m] =
          ep.first_alert_step[m] < 0 ? step : std::min(ep.first_alert_step[m], step);
    };
    std::map<int, storage::StepRow> scores;
    for (auto& s : detail.value().steps) {
      // The recorded thresholds (the same at every step of an episode) and crossings: the
      // service publishes FailureAlerts for its alert methods only, but flags every one.
      const double thresholds[4] = {s.threshold_perturbation, s.threshold_sampling,
                                    s.consistency_valid ? s.threshold_consistency : NAN,
                                    s.fused_valid ? s.threshold_fused : NAN};
      const bool alerts[4] = {s.alert_perturbation, s.sampling_valid && s.alert_sampling,
                              s.consistency_valid && s.alert_consistency,
                              s.fused_valid && s.alert_fused};
      for (int m = 0; m < 4; ++m) {
        if (std::isfinite(thresholds[m])) ep.threshold[m] = thresholds[m];
        if (alerts[m]) crossed(m, s.step);
      }
      ep.sampling = ep.sampling || s.sampling_valid;
      scores[s.step] = std::move(s);
    }
    for (const auto& a : detail.value().alerts) {
      const int m = method_index(a.method);
      if (m < 0) continue;
      crossed(m, a.step);
      if (std::isfinite(a.threshold)) ep.threshold[m] = a.threshold;
    }
    auto obs =
        db.prepare("SELECT step, proprio FROM observations WHERE episode_id = ?1 ORDER BY step");
    obs.bind(1, id);
    while (obs.step()) {
      RecordedQuery q;
      q.step = int(obs.int64(0));
      const auto proprio = obs.floats(1);
      if (proprio.size() != q.proprio.size()) {
        return Status::Error("episode '" + id + "' step " + std::to_string(q.step) +
                             ": proprio has " + std::to_string(proprio.size()) +
                             " values, expected 8");
      }
      std::copy(proprio.begin(), proprio.end(), q.proprio.begin());
      if (auto it = scores.find(q.step); it != scores.end()) {
        q.has_scores = true;
        q.scores = it->second;
      }
      ep.queries.push_back(std::move(q));
    }
    if (with_frames) {
      std::map<int, RecordedQuery*> by_step;
      for (auto& q : ep.queries) by_step[q.step] = &q;
      auto frames =
          db.prepare("SELECT step, camera, png FROM frames WHERE episode_id = ?1 ORDER BY step");
      frames.bind(1, id);
      std::vector<std::uint8_t> rgb;
      while (frames.step()) {
        const int step = int(frames.int64(0));
        const std::string camera = frames.text(1);
        auto it = by_step.find(step);
        if (it == by_step.end() || (camera != "agentview" && camera != "wrist")) continue;
        int w = 0, h = 0;
        if (!decode_png_rgb8(frames.blob(2), rgb, w, h) || w != h) {
          return Status::Error("episode '" + id + "' step " + std::to_string(step) + " camera '" +
                               camera + "': the stored frame is not a square PNG image");
        }
        RecordedQuery& q = *it->second;
        if (q.image_size && q.image_size != w) {
          return Status::Error("episode '" + id + "' step " + std::to_string(step) +
                               ": the cameras' frames differ in size");
        }
        q.image_size = w;
        (camera == "agentview" ? q.agentview : q.wrist) = rgb;
      }
    }
  } catch (const std::exception& e) {
    return Status::Error("episode '" + id + "': " + e.what());
  }
  if (ep.queries.empty()) {
    return Status::Error("episode '" + id + "' has no stored observations (nothing to replay)");
  }
  return ep;
}

}  // namespace qualm::replay
