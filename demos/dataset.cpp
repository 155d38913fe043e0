// Dataset file format (docs/dataset.md):
//   file header: "QUALMDS1" (8 bytes) | u32 version = 1 | u32 image_width | u32 image_height
//   demo record: u32 'DEMO' | u32 meta_len | meta JSON | u64 body_len | body | u32 fnv1a(body)
//   body, per step: f32 proprio[8] | f32 action[7] | [f32 waypoint[3] if meta "waypoint"] |
//                   u32 n | PNG agentview | u32 n | PNG wrist
// All integers and floats little-endian. PNGs are RGB; the agent view PNG of step s > 0 holds
// (image[s] - image[s-1]) mod 256 per byte (step 0 holds the image itself).
#include "demos/dataset.hpp"

#include "base/parallel.hpp"

#include <algorithm>
#include <atomic>
#include <cstring>
#include <exception>
#include <filesystem>
#include <fstream>
#include <set>
#include <stdexcept>
#include <thread>
#include <tuple>

#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

namespace qualm::demos {
namespace {

constexpr char kMagic[8] = {'Q', 'U', 'A', 'L', 'M', 'D', 'S', '1'};
constexpr std::uint32_t kVersion = 1;
constexpr std::uint32_t kDemoMagic = 0x4f4d4544;  // "DEMO"
constexpr std::size_t kHeaderBytes = 20;

std::uint32_t fnv1a(const std::uint8_t* p, std::size_t n) {
  std::uint32_t h = 2166136261u;
  for (std::size_t i = 0; i < n; ++i) h = (h ^ p[i]) * 16777619u;
  return h;
}

template <typename T>
void put(std::vector<std::uint8_t>& out, T v) {
  std::uint8_t b[sizeof(T)];
  std::memcpy(b, &v, sizeof(T));
  out.insert(out.end(), b, b + sizeof(T));
}

// prev != nullptr: store (rgb - prev) mod 256 (the agent view barely changes between steps,
// so the difference is mostly zeros and compresses well).
void put_png(std::vector<std::uint8_t>& out, const std::vector<std::uint8_t>& rgb, int w, int h,
             const std::vector<std::uint8_t>* prev) {
  if (rgb.size() != static_cast<std::size_t>(w) * h * 3)
    throw std::invalid_argument("dataset: image has " + std::to_string(rgb.size()) +
                                " bytes, expected " + std::to_string(w * h * 3));
  std::vector<std::uint8_t> delta;
  const std::uint8_t* data = rgb.data();
  if (prev) {
    delta.resize(rgb.size());
    for (std::size_t i = 0; i < rgb.size(); ++i)
      delta[i] = static_cast<std::uint8_t>(rgb[i] - (*prev)[i]);
    data = delta.data();
  }
  cv::Mat src(h, w, CV_8UC3, const_cast<std::uint8_t*>(data));
  cv::Mat bgr;
  cv::cvtColor(src, bgr, cv::COLOR_RGB2BGR);
  std::vector<std::uint8_t> png;
  cv::imencode(".png", bgr, png, {cv::IMWRITE_PNG_COMPRESSION, 6});
  put<std::uint32_t>(out, static_cast<std::uint32_t>(png.size()));
  out.insert(out.end(), png.begin(), png.end());
}

// Cursor over a byte buffer that reports where it ran out.
struct Reader {
  const std::string& path;
  const std::vector<std::uint8_t>& data;
  std::size_t pos = 0;
  int demo = -1;

  [[noreturn]] void fail(const std::string& why) const {
    throw std::runtime_error(path + ": demo " + std::to_string(demo) + " at byte offset " +
                             std::to_string(pos) + ": " + why);
  }
  void need(std::size_t n) const {
    if (data.size() - pos < n) fail("truncated (need " + std::to_string(n) + " more bytes)");
  }
  template <typename T>
  T get() {
    need(sizeof(T));
    T v;
    std::memcpy(&v, data.data() + pos, sizeof(T));
    pos += sizeof(T);
    return v;
  }
};

void check_header(const std::string& path, const std::vector<std::uint8_t>& data, int& w, int& h) {
  if (data.size() < kHeaderBytes || std::memcmp(data.data(), kMagic, 8) != 0)
    throw std::runtime_error(path + ": not a Qualm dataset (bad magic)");
  std::uint32_t version, uw, uh;
  std::memcpy(&version, data.data() + 8, 4);
  std::memcpy(&uw, data.data() + 12, 4);
  std::memcpy(&uh, data.data() + 16, 4);
  if (version != kVersion)
    throw std::runtime_error(path + ": dataset version " + std::to_string(version) +
                             ", this build reads version " + std::to_string(kVersion));
  w = static_cast<int>(uw);
  h = static_cast<int>(uh);
}

std::vector<std::uint8_t> slurp(const std::string& path) {
  std::ifstream in(path, std::ios::binary | std::ios::ate);
  if (!in) throw std::runtime_error(path + ": cannot open");
  std::vector<std::uint8_t> data(static_cast<std::size_t>(in.tellg()));
  in.seekg(0);
  in.read(reinterpret_cast<char*>(data.data()), static_cast<std::streamsize>(data.size()));
  if (!in) throw std::runtime_error(path + ": read failed");
  return data;
}

// Parses one demo starting at r.pos; decode_images=false only walks the record.
Demo parse_demo(Reader& r, int w, int h, bool decode_images) {
  Demo d;
  if (r.get<std::uint32_t>() != kDemoMagic) {
    r.pos -= 4;
    r.fail("bad record magic");
  }
  std::uint32_t meta_len = r.get<std::uint32_t>();
  r.need(meta_len);
  nlohmann::json meta;
  try {
    meta = nlohmann::json::parse(r.data.begin() + r.pos, r.data.begin() + r.pos + meta_len);
    d.suite = meta.at("suite").get<std::string>();
    d.task = meta.at("task").get<int>();
    d.seed = meta.at("seed").get<std::uint64_t>();
    d.instruction = meta.at("instruction").get<std::string>();
    d.success = meta.at("success").get<bool>();
    d.label = meta.value("label", std::string("executed"));
    d.has_waypoints = meta.value("waypoint", false);
  } catch (const std::exception& e) {
    r.fail(std::string("bad metadata: ") + e.what());
  }
  r.pos += meta_len;
  std::uint64_t steps = meta.value("steps", 0);
  // Files written before the delta codec have no "agentview" field: plain PNGs.
  const std::string agent_codec = meta.value("agentview", std::string("png"));
  if (agent_codec != "png" && agent_codec != "png-delta")
    r.fail("unknown image codec '" + agent_codec + "'");
  const bool agent_delta = agent_codec == "png-delta";
  std::uint64_t body_len = r.get<std::uint64_t>();
  r.need(body_len + 4);
  std::size_t body_start = r.pos;
  std::uint32_t sum;
  std::memcpy(&sum, r.data.data() + body_start + body_len, 4);
  if (fnv1a(r.data.data() + body_start, body_len) != sum) r.fail("checksum mismatch");
  d.image_width = w;
  d.image_height = h;
  if (decode_images) d.steps.resize(steps);
  for (std::uint64_t s = 0; s < steps; ++s) {
    DemoStep* st = decode_images ? &d.steps[s] : nullptr;
    for (int i = 0; i < 8; ++i) {
      float v = r.get<float>();
      if (st) st->proprio[i] = v;
    }
    for (int i = 0; i < 7; ++i) {
      float v = r.get<float>();
      if (st) st->action[i] = v;
    }
    if (d.has_waypoints)
      for (int i = 0; i < 3; ++i) {
        float v = r.get<float>();
        if (st) st->waypoint[i] = v;
      }
    for (int cam = 0; cam < 2; ++cam) {
      std::uint32_t n = r.get<std::uint32_t>();
      r.need(n);
      if (st) {
        cv::Mat buf(1, static_cast<int>(n), CV_8UC1,
                    const_cast<std::uint8_t*>(r.data.data() + r.pos));
        cv::Mat bgr = cv::imdecode(buf, cv::IMREAD_COLOR);
        if (bgr.empty() || bgr.cols != w || bgr.rows != h)
          r.fail("bad PNG image at step " + std::to_string(s));
        cv::Mat rgb;
        cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
        auto& dst = cam == 0 ? st->agentview : st->wrist;
        dst.assign(rgb.data, rgb.data + static_cast<std::size_t>(w) * h * 3);
        if (cam == 0 && s > 0 && agent_delta) {  // agent view: difference to the previous step
          const auto& prev = d.steps[s - 1].agentview;
          for (std::size_t i = 0; i < dst.size(); ++i)
            dst[i] = static_cast<std::uint8_t>(dst[i] + prev[i]);
        }
      }
      r.pos += n;
    }
  }
  if (r.pos != body_start + body_len) r.fail("body length does not match its steps");
  r.pos += 4;
  return d;
}

}  // namespace

struct DatasetWriter::Impl {
  std::string path;
  int width, height;
  std::ofstream out;
  std::set<std::tuple<std::string, int, std::uint64_t>> keys;
  int count = 0;
};

DatasetWriter::DatasetWriter(const std::string& path, int image_width, int image_height)
    : impl_(new Impl{path, image_width, image_height, {}, {}, 0}) {
  namespace fs = std::filesystem;
  if (fs::exists(path) && fs::file_size(path) > 0) {
    std::vector<std::uint8_t> data = slurp(path);
    int w = 0, h = 0;
    check_header(path, data, w, h);
    if (w != image_width || h != image_height) {
      delete impl_;
      throw std::runtime_error(path + ": dataset has " + std::to_string(w) + "x" +
                               std::to_string(h) + " images, asked for " +
                               std::to_string(image_width) + "x" + std::to_string(image_height));
    }
    Reader r{path, data, kHeaderBytes};
    std::size_t good = r.pos;
    while (r.pos < data.size()) {
      r.demo = impl_->count;
      try {
        Demo d = parse_demo(r, w, h, false);
        impl_->keys.insert({d.suite, d.task, d.seed});
        ++impl_->count;
        good = r.pos;
      } catch (const std::runtime_error&) {
        break;  // an interrupted append: drop the partial record
      }
    }
    data.clear();
    if (good < fs::file_size(path)) fs::resize_file(path, good);
    impl_->out.open(path, std::ios::binary | std::ios::app);
  } else {
    impl_->out.open(path, std::ios::binary | std::ios::trunc);
    std::vector<std::uint8_t> header(kMagic, kMagic + 8);
    put<std::uint32_t>(header, kVersion);
    put<std::uint32_t>(header, static_cast<std::uint32_t>(image_width));
    put<std::uint32_t>(header, static_cast<std::uint32_t>(image_height));
    impl_->out.write(reinterpret_cast<const char*>(header.data()), header.size());
    impl_->out.flush();
  }
  if (!impl_->out) {
    delete impl_;
    throw std::runtime_error(path + ": cannot open for writing");
  }
}

DatasetWriter::~DatasetWriter() { delete impl_; }

void DatasetWriter::append(const Demo& demo) {
  Impl& m = *impl_;
  if (demo.image_width != m.width || demo.image_height != m.height)
    throw std::invalid_argument(m.path + ": demo images are " + std::to_string(demo.image_width) +
                                "x" + std::to_string(demo.image_height) + ", dataset is " +
                                std::to_string(m.width) + "x" + std::to_string(m.height));
  nlohmann::json meta = {{"suite", demo.suite},       {"task", demo.task},
                         {"seed", demo.seed},         {"instruction", demo.instruction},
                         {"success", demo.success},   {"label", demo.label},
                         {"agentview", "png-delta"},  {"wrist", "png"},
                         {"steps", demo.steps.size()}};
  if (demo.has_waypoints) meta["waypoint"] = true;
  std::string meta_s = meta.dump();
  std::vector<std::uint8_t> body;
  body.reserve(demo.steps.size() * 8000);
  std::vector<std::uint8_t> zeros(static_cast<std::size_t>(m.width) * m.height * 3, 0);
  const std::vector<std::uint8_t>* prev = &zeros;
  for (const auto& s : demo.steps) {
    for (float v : s.proprio) put(body, v);
    for (float v : s.action) put(body, v);
    if (demo.has_waypoints)
      for (float v : s.waypoint) put(body, v);
    put_png(body, s.agentview, m.width, m.height, prev);
    put_png(body, s.wrist, m.width, m.height, nullptr);
    prev = &s.agentview;
  }
  std::vector<std::uint8_t> rec;
  put<std::uint32_t>(rec, kDemoMagic);
  put<std::uint32_t>(rec, static_cast<std::uint32_t>(meta_s.size()));
  rec.insert(rec.end(), meta_s.begin(), meta_s.end());
  put<std::uint64_t>(rec, body.size());
  rec.insert(rec.end(), body.begin(), body.end());
  put<std::uint32_t>(rec, fnv1a(body.data(), body.size()));
  m.out.write(reinterpret_cast<const char*>(rec.data()), static_cast<std::streamsize>(rec.size()));
  m.out.flush();
  if (!m.out) throw std::runtime_error(m.path + ": write failed");
  m.keys.insert({demo.suite, demo.task, demo.seed});
  ++m.count;
}

int DatasetWriter::size() const { return impl_->count; }

bool DatasetWriter::contains(const std::string& suite, int task, std::uint64_t seed) const {
  return impl_->keys.count({suite, task, seed}) > 0;
}

std::vector<Demo> read_dataset(const std::string& path) {
  std::vector<std::uint8_t> data = slurp(path);
  int w = 0, h = 0;
  check_header(path, data, w, h);
  // Pass 1 walks the records (checking lengths and hashes); pass 2 decodes the PNGs of
  // different demos on several threads.
  std::vector<std::size_t> starts;
  Reader r{path, data, kHeaderBytes};
  while (r.pos < data.size()) {
    r.demo = static_cast<int>(starts.size());
    starts.push_back(r.pos);
    parse_demo(r, w, h, false);
  }
  std::vector<Demo> out(starts.size());
  const int threads = int(std::max(1u, std::min(4u, std::thread::hardware_concurrency())));
  base::parallel_for(starts.size(), threads, [&](std::size_t i) {
    Reader ri{path, data, starts[i], static_cast<int>(i)};
    out[i] = parse_demo(ri, w, h, true);
  });
  return out;
}

}  // namespace qualm::demos
