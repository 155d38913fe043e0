#include "services/dashboard/fixture.hpp"

#include "storage/database.hpp"
#include "storage/writer.hpp"

#include <zlib.h>
#include <nlohmann/json.hpp>

#include <algorithm>
#include <array>
#include <chrono>
#include <cmath>
#include <deque>
#include <filesystem>
#include <random>

namespace qualm::dashboard {
namespace {

using nlohmann::json;
using namespace storage;

constexpr int kH = 8, kD = 7, kWindow = 5;
constexpr double kPi = 3.14159265358979323846;

const std::array<const char*, 4> kSuites = {"spatial", "object", "goal", "long"};
const std::array<const char*, 5> kShifts = {"", "pos", "env", "obj", "lang"};
const std::array<std::array<const char*, 4>, 4> kInstructions = {{
    {"pick up the black bowl next to the plate and place it on the plate",
     "pick up the black bowl on the cookie box and place it on the plate",
     "pick up the black bowl in the top drawer and place it on the plate",
     "pick up the black bowl between the plate and the ramekin and place it on the plate"},
    {"pick up the alphabet soup and place it in the basket",
     "pick up the cream cheese and place it in the basket",
     "pick up the tomato sauce and place it in the basket",
     "pick up the butter and place it in the basket"},
    {"open the middle drawer of the cabinet", "put the bowl on the stove",
     "push the plate to the front of the stove", "put the cream cheese in the bowl"},
    {"put both the alphabet soup and the tomato sauce in the basket",
     "turn on the stove and put the moka pot on it",
     "put the black bowl in the bottom drawer and close it", "put both moka pots on the stove"},
}};

std::uint32_t crc32_of(const std::string& type, const std::vector<std::uint8_t>& data) {
  uLong crc = crc32(0L, reinterpret_cast<const Bytef*>(type.data()), uInt(type.size()));
  if (!data.empty()) crc = crc32(crc, data.data(), uInt(data.size()));
  return std::uint32_t(crc);
}

void put32(std::vector<std::uint8_t>& out, std::uint32_t v) {
  for (int s = 24; s >= 0; s -= 8) out.push_back(std::uint8_t(v >> s));
}

void chunk(std::vector<std::uint8_t>& out, const std::string& type,
           const std::vector<std::uint8_t>& data) {
  put32(out, std::uint32_t(data.size()));
  out.insert(out.end(), type.begin(), type.end());
  out.insert(out.end(), data.begin(), data.end());
  put32(out, crc32_of(type, data));
}

// A tiny software painter for the fixture's camera frames.
struct Canvas {
  int w, h;
  std::vector<std::uint8_t> rgb;
  Canvas(int width, int height) : w(width), h(height), rgb(std::size_t(width * height * 3)) {}
  void set(int x, int y, std::array<double, 3> c) {
    if (x < 0 || y < 0 || x >= w || y >= h) return;
    for (int k = 0; k < 3; ++k)
      rgb[std::size_t((y * w + x) * 3 + k)] =
          std::uint8_t(std::clamp(c[std::size_t(k)], 0.0, 255.0));
  }
  void rect(double x0, double y0, double x1, double y1, std::array<double, 3> c) {
    for (int y = int(y0 * h); y < int(y1 * h); ++y)
      for (int x = int(x0 * w); x < int(x1 * w); ++x) set(x, y, c);
  }
  void disc(double cx, double cy, double r, std::array<double, 3> c) {
    for (int y = int((cy - r) * h); y <= int((cy + r) * h); ++y)
      for (int x = int((cx - r) * w); x <= int((cx + r) * w); ++x) {
        const double dx = (x + 0.5) / w - cx, dy = (y + 0.5) / h - cy;
        if (dx * dx + dy * dy <= r * r) set(x, y, c);
      }
  }
};

struct Scene {
  std::array<double, 3> table, wall, object, target;
  double light = 1.0;
};

// Gripper position (image coordinates) along an episode: approach the object, carry it
// to the target; a failing episode drifts away after `onset`.
std::array<double, 2> gripper_at(double t, double onset, bool failing, double ox, double oy,
                                 double tx, double ty) {
  double x, y;
  if (t < 0.45) {
    const double a = t / 0.45;
    x = 0.5 + (ox - 0.5) * a;
    y = 0.35 + (oy - 0.35) * a;
  } else {
    const double a = (t - 0.45) / 0.55;
    x = ox + (tx - ox) * a;
    y = oy + (ty - oy) * a;
  }
  if (failing && t > onset) {
    const double drift = (t - onset) * 0.6;
    x += drift * std::sin(7.0 * t);
    y -= drift * 0.4;
  }
  return {x, y};
}

std::vector<std::uint8_t> render(const Scene& s, bool wrist, int size, double t, double onset,
                                 bool failing, double ox, double oy, double tx, double ty) {
  Canvas c(size, size);
  auto shade = [&](std::array<double, 3> col, double f) {
    return std::array<double, 3>{col[0] * f * s.light, col[1] * f * s.light, col[2] * f * s.light};
  };
  const auto g = gripper_at(t, onset, failing, ox, oy, tx, ty);
  const bool carrying = t >= 0.45 && !(failing && t > onset);
  const double px = carrying ? g[0] : ox, py = carrying ? g[1] + 0.06 : oy;
  if (!wrist) {
    for (int y = 0; y < size; ++y) {
      const double v = double(y) / size;
      for (int x = 0; x < size; ++x)
        c.set(x, y, v < 0.38 ? shade(s.wall, 0.8 + 0.4 * v) : shade(s.table, 0.7 + 0.5 * v));
    }
    c.disc(tx, ty, 0.09, shade(s.target, 1.0));
    c.disc(tx, ty, 0.05, shade(s.target, 0.8));
    c.rect(px - 0.05, py - 0.05, px + 0.05, py + 0.05, shade(s.object, 1.0));
    c.rect(px - 0.05, py - 0.05, px + 0.05, py - 0.035, shade(s.object, 1.3));
    // Gripper: a palm and two fingers.
    c.rect(g[0] - 0.06, g[1] - 0.13, g[0] + 0.06, g[1] - 0.09, {70, 72, 80});
    c.rect(g[0] - 0.01, g[1] - 0.30, g[0] + 0.01, g[1] - 0.13, {90, 92, 100});
    const double open = carrying ? 0.055 : 0.075;
    c.rect(g[0] - open, g[1] - 0.09, g[0] - open + 0.02, g[1] - 0.01, {50, 52, 58});
    c.rect(g[0] + open - 0.02, g[1] - 0.09, g[0] + open, g[1] - 0.01, {50, 52, 58});
  } else {
    // Wrist view: the table under the gripper, the object large when close.
    for (int y = 0; y < size; ++y)
      for (int x = 0; x < size; ++x) {
        const double grain = 0.92 + 0.08 * std::sin(0.7 * x + 0.2 * y);
        c.set(x, y, shade(s.table, grain));
      }
    const double dx = px - g[0], dy = py - g[1];
    const double scale = 3.0;
    c.disc(0.5 + (tx - g[0]) * scale, 0.5 + (ty - g[1]) * scale, 0.25, shade(s.target, 1.0));
    const double cx = 0.5 + dx * scale, cy = 0.55 + dy * scale;
    c.rect(cx - 0.16, cy - 0.16, cx + 0.16, cy + 0.16, shade(s.object, 1.0));
    const double open = carrying ? 0.2 : 0.3;
    c.rect(0.5 - open - 0.06, 0.0, 0.5 - open, 0.35, {45, 47, 52});
    c.rect(0.5 + open, 0.0, 0.5 + open + 0.06, 0.35, {45, 47, 52});
  }
  return encode_png(size, size, c.rgb);
}

// Binormal ROC with the given AUC, as [[fpr, tpr], ...] from (0,0) to (1,1).
json roc_points(double auc) {
  auto phi = [](double z) { return 0.5 * std::erfc(-z / std::sqrt(2.0)); };
  double lo = -6, hi = 6;
  for (int i = 0; i < 60; ++i) {
    const double mid = 0.5 * (lo + hi);
    (phi(mid) < auc ? lo : hi) = mid;
  }
  const double d = std::sqrt(2.0) * lo;
  json points = json::array({json::array({0.0, 0.0})});
  for (double z = 4.0; z >= -4.0; z -= 0.25) {
    const double fpr = 1 - phi(z), tpr = 1 - phi(z - d);
    points.push_back({std::round(fpr * 1e4) / 1e4, std::round(tpr * 1e4) / 1e4});
  }
  points.push_back({1.0, 1.0});
  return points;
}

double r3(double v) { return std::round(v * 1000) / 1000; }

// eval_runs.results in the shape `qualm eval` writes (eval/report.cpp, docs/api.md).
json eval_results(std::mt19937_64& rng) {
  std::normal_distribution<double> n01(0, 1);
  auto ci = [](double v, double w) { return json{r3(v - w), r3(std::min(1.0, v + w))}; };
  json table1 = json::array(), table2 = json::array(), sweep = json::array(), roc = json::object();
  for (const char* suite : kSuites) {
    for (const char* shift : {"pos", "env", "obj", "lang"}) {
      if ((std::string(shift) == "obj" || std::string(shift) == "lang") &&
          (std::string(suite) == "long" || std::string(suite) == "object"))
        continue;  // not every suite has every shift
      const std::string name = std::string(suite) + "-" + shift;
      const double pf = std::clamp(0.86 + 0.05 * n01(rng), 0.6, 0.98);
      const double sf = std::clamp(0.79 + 0.05 * n01(rng), 0.55, pf - 0.01);
      const double pe = std::clamp(pf - 0.07 + 0.03 * n01(rng), 0.55, 0.95);
      const double se = std::clamp(sf - 0.06 + 0.03 * n01(rng), 0.5, 0.9);
      const int n = 100;
      const int successes = int(std::clamp(55 + 10 * n01(rng), 20.0, 90.0));
      auto method = [&](double full, double early) {
        return json{{"auc_full", r3(full)},
                    {"ci_full", ci(full, 0.05)},
                    {"auc_early", r3(early)},
                    {"ci_early", ci(early, 0.055)}};
      };
      table1.push_back(
          {{"suite", name},
           {"n", n},
           {"successes", successes},
           {"success_rate", r3(successes / double(n))},
           {"sampling", method(sf, se)},
           {"perturbation", method(pf, pe)},
           {"paired",
            {{"diff_full", r3(pf - sf)},
             {"ci_full", {r3(pf - sf - 0.04), r3(pf - sf + 0.04)}},
             {"p_full", r3(std::clamp(0.02 * std::exp(-10 * (pf - sf)), 0.0001, 1.0))},
             {"diff_early", r3(pe - se)},
             {"ci_early", {r3(pe - se - 0.045), r3(pe - se + 0.045)}},
             {"p_early", r3(std::clamp(0.03 * std::exp(-10 * (pe - se)), 0.0001, 1.0))}}}});
      for (int k : {2, 3, 5, 8}) {
        table2.push_back({{"suite", name},
                          {"K", k},
                          {"perturbation_auc", r3(pf - 0.01 + 0.003 * k + 0.01 * n01(rng))},
                          {"sampling_auc", r3(sf - 0.03 + 0.006 * k + 0.01 * n01(rng))},
                          {"perturbation_auc_early", r3(pe - 0.01 + 0.003 * k)},
                          {"sampling_auc_early", r3(se - 0.03 + 0.006 * k)}});
      }
      for (double sigma : {0.05, 0.1, 0.25, 0.5, 1.0}) {
        const double drop = 0.12 * std::pow(std::log(sigma / 0.25), 2) / 2.0;
        sweep.push_back({{"suite", name},
                         {"sigma", sigma},
                         {"K", 5},
                         {"auc", r3(pf - drop + 0.01 * n01(rng))},
                         {"auc_early", r3(pe - drop + 0.01 * n01(rng))}});
      }
      roc[name] = {{"perturbation", roc_points(pf)}, {"sampling", roc_points(sf)}};
    }
  }
  json conformal = json::array();
  for (const char* m : {"perturbation", "sampling"}) {
    for (double alpha : {0.05, 0.1, 0.2}) {
      const bool p = std::string(m) == "perturbation";
      const double tpr = (p ? 0.62 : 0.48) + 0.8 * alpha, tnr = 1 - alpha * 0.9;
      conformal.push_back({{"method", m},
                           {"alpha", alpha},
                           {"delta", r3((p ? 0.014 : 0.022) * (1.2 - alpha))},
                           {"n_calibration", 50},
                           {"note", ""},
                           {"heldout_false_alarm", r3(alpha * 0.9)},
                           {"heldout_n", 50},
                           {"pooled",
                            {{"tpr", r3(tpr)},
                             {"tnr", r3(tnr)},
                             {"balanced_accuracy", r3((tpr + tnr) / 2)},
                             {"median_detection_time", r3(p ? 0.41 : 0.55)}}},
                           {"by_suite", json::object()}});
    }
  }
  return {{"K", 5},
          {"sigma", 0.25},
          {"table1", table1},
          {"table2", table2},
          {"sigma_sweep", sweep},
          {"roc", roc},
          {"conformal", conformal}};
}

}  // namespace

std::vector<std::uint8_t> encode_png(int width, int height, const std::vector<std::uint8_t>& rgb) {
  std::vector<std::uint8_t> raw;
  raw.reserve(std::size_t(height) * (std::size_t(width) * 3 + 1));
  for (int y = 0; y < height; ++y) {
    raw.push_back(0);  // filter: none
    const auto* row = rgb.data() + std::size_t(y) * std::size_t(width) * 3;
    raw.insert(raw.end(), row, row + std::size_t(width) * 3);
  }
  uLongf size = compressBound(uLong(raw.size()));
  std::vector<std::uint8_t> z(size);
  compress2(z.data(), &size, raw.data(), uLong(raw.size()), 6);
  z.resize(size);
  std::vector<std::uint8_t> png = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1a, '\n'};
  std::vector<std::uint8_t> ihdr;
  put32(ihdr, std::uint32_t(width));
  put32(ihdr, std::uint32_t(height));
  ihdr.insert(ihdr.end(), {8, 2, 0, 0, 0});  // 8-bit RGB, deflate, no filter, no interlace
  chunk(png, "IHDR", ihdr);
  chunk(png, "IDAT", z);
  chunk(png, "IEND", {});
  return png;
}

Status write_fixture(const std::string& path, const FixtureOptions& o) {
  if (std::filesystem::exists(path)) return Status::Error(path + ": already exists");
  if (o.robots < 1 || o.episodes < 0 || o.min_queries < 1 || o.max_queries < o.min_queries) {
    return Status::Error("fixture: bad options");
  }
  WriterOptions wo;
  wo.max_batch = 8192;
  auto opened = EpisodeWriter::open(path, wo);
  if (!opened.ok()) return opened.status();
  auto& writer = *opened.value();
  std::mt19937_64 rng(o.seed);
  std::uniform_real_distribution<double> u01(0, 1);
  std::normal_distribution<double> n01(0, 1);

  const std::uint64_t spacing = 45'000'000'000ull;  // between episode starts (any robot)
  const std::uint64_t now = std::uint64_t(std::chrono::duration_cast<std::chrono::nanoseconds>(
                                              std::chrono::system_clock::now().time_since_epoch())
                                              .count());
  const std::uint64_t t0 = o.t0_ns ? o.t0_ns : now - std::uint64_t(o.episodes) * spacing;
  const int max_steps = 4 * o.max_queries;

  for (int i = 0; i < o.episodes; ++i) {
    const int r = i % o.robots;
    const std::string robot = "robot-" + std::to_string(r + 1);
    const int suite_index = int(rng() % kSuites.size());
    const bool nominal = u01(rng) < 0.35;
    const std::string shift = nominal ? "" : kShifts[1 + rng() % 4];
    const std::string suite =
        std::string(kSuites[std::size_t(suite_index)]) + (shift.empty() ? "" : "-" + shift);
    const int task = int(rng() % 4);
    const bool failing = u01(rng) < (nominal ? 0.15 : 0.5);
    const int per_robot_index = i / o.robots;
    const int per_robot_total = (o.episodes - r + o.robots - 1) / o.robots;
    const bool running = per_robot_index >= per_robot_total - o.running;
    char id[96];
    const std::uint64_t started = t0 + std::uint64_t(i) * spacing;
    std::snprintf(id, sizeof id, "%s-%06d", robot.c_str(), 1000 + i);
    const std::string episode = id;
    std::string instruction = kInstructions[std::size_t(suite_index)][std::size_t(task)];
    if (shift == "lang") instruction = "could you " + instruction + ", please";
    writer.put(EpisodeStartRecord{episode, robot, suite, shift, task, rng() % 100000, instruction,
                                  max_steps, "qualm-vla-s", started});

    int queries =
        failing ? o.max_queries
                : o.min_queries + int(rng() % std::uint64_t(o.max_queries - o.min_queries + 1));
    if (running) queries = std::max(3, queries / 2);
    const double onset = 0.25 + 0.35 * u01(rng);  // fraction of the episode
    const double base = 0.003 + 0.002 * u01(rng);
    Scene scene{{150, 118, 88}, {200, 205, 212}, {200, 60, 50}, {235, 235, 228}, 1.0};
    const std::array<std::array<double, 3>, 4> objects = {
        {{200, 60, 50}, {60, 140, 200}, {230, 180, 40}, {90, 170, 90}}};
    scene.object = objects[std::size_t(task)];
    if (shift == "env") {
      scene.table = {90, 96, 110};
      scene.wall = {120, 100, 140};
      scene.light = 0.8;
    }
    if (shift == "obj") scene.object = {240, 120, 220};
    double ox = 0.3 + 0.15 * u01(rng), oy = 0.62 + 0.1 * u01(rng);
    double tx = 0.65 + 0.15 * u01(rng), ty = 0.6 + 0.15 * u01(rng);
    if (shift == "pos") std::swap(ox, tx);

    std::deque<double> wp, ws;
    double mp = 0, ms = 0;
    bool ap = false, as = false;
    for (int q = 0; q < queries; ++q) {
      const double t = double(q) / std::max(1, o.max_queries - 1);
      const double over = failing && t > onset ? (t - onset) * o.max_queries : 0.0;
      const double up = base * (1 + 0.16 * over) * std::exp(0.35 * n01(rng));
      const double us = 1.6 * base * (1 + 0.04 * over) * std::exp(0.45 * n01(rng));
      auto window = [](std::deque<double>& w, double v) {
        w.push_back(v);
        if (w.size() > std::size_t(kWindow)) w.pop_front();
        double s = 0;
        for (double x : w) s += x;
        return s / double(w.size());
      };
      StepRecord s;
      s.episode_id = episode;
      s.robot_id = robot;
      s.step = 4 * q;
      s.query = q;
      s.stamp_ns = started + std::uint64_t(s.step) * 50'000'000ull;
      s.perturbation.chunk = up;
      s.perturbation.window = window(wp, up);
      mp = std::max(mp, s.perturbation.window);
      s.perturbation.running_max = mp;
      s.perturbation.threshold = o.threshold_perturbation;
      s.sampling.chunk = us;
      s.sampling.window = window(ws, us);
      ms = std::max(ms, s.sampling.window);
      s.sampling.running_max = ms;
      s.sampling.threshold = o.threshold_sampling;
      const bool first_p = !ap && s.perturbation.window > o.threshold_perturbation;
      const bool first_s = !as && s.sampling.window > o.threshold_sampling;
      ap = ap || first_p;
      as = as || first_s;
      s.perturbation.alert = ap;
      s.sampling.alert = as;
      writer.put(s);
      if (first_p)
        writer.put(AlertRecord{episode, robot, "perturbation", s.step, s.perturbation.window,
                               o.threshold_perturbation, 0.1, s.stamp_ns});
      if (first_s)
        writer.put(AlertRecord{episode, robot, "sampling", s.step, s.sampling.window,
                               o.threshold_sampling, 0.1, s.stamp_ns});

      ChunkRecord c;
      c.episode_id = episode;
      c.robot_id = robot;
      c.step = s.step;
      c.model_id = "qualm-vla-s";
      c.head = "flow";
      c.horizon = kH;
      c.action_dim = kD;
      c.samples = 5;
      c.sigma = 0.25;
      c.inference_ms = 18 + 3 * u01(rng);
      c.stamp_ns = s.stamp_ns;
      c.nominal.resize(kH * kD);
      for (int h = 0; h < kH; ++h) {
        const double tt = double(4 * q + h) / max_steps;
        const double jitter = failing && t > onset ? 0.25 * (t - onset) : 0.0;
        for (int d = 0; d < kD; ++d) {
          double v;
          if (d < 3) {
            v = 0.6 * std::sin(2 * kPi * (tt * (1 + d) + 0.2 * d)) * std::exp(-1.5 * tt);
          } else if (d < 6) {
            v = 0.15 * std::sin(2 * kPi * (2 * tt + 0.3 * d));
          } else {
            v = tt < 0.4 ? -1.0 : 1.0;  // gripper: open, then closed
          }
          v += jitter * n01(rng) + 0.02 * n01(rng);
          c.nominal[std::size_t(h * kD + d)] = float(std::clamp(v, -1.0, 1.0));
        }
      }
      writer.put(std::move(c));

      if (o.frame_every > 0 && q % o.frame_every == 0) {
        ObservationRecord obs;
        obs.episode_id = episode;
        obs.robot_id = robot;
        obs.step = s.step;
        obs.stamp_ns = s.stamp_ns;
        obs.proprio.assign(8, 0.f);
        for (bool wrist : {false, true}) {
          FrameRecord f;
          f.camera = wrist ? "wrist" : "agentview";
          f.width = f.height = o.frame_size;
          f.png = render(scene, wrist, o.frame_size, t, onset, failing, ox, oy, tx, ty);
          obs.frames.push_back(std::move(f));
        }
        writer.put(std::move(obs));
      }
    }
    if (!running) {
      const std::string outcome = failing ? (u01(rng) < 0.1 ? "aborted" : "failure") : "success";
      writer.put(EpisodeEndRecord{episode, robot, outcome, 4 * queries,
                                  outcome == "aborted" ? "timeout" : "",
                                  started + std::uint64_t(4 * queries) * 50'000'000ull});
    }
  }
  if (Status s = writer.flush(); !s.ok()) return s;
  opened.value().reset();

  if (o.eval_run) {
    auto db = Database::open(path, OpenMode::kReadWrite);
    if (!db.ok()) return db.status();
    try {
      auto run = db.value()->prepare("INSERT INTO eval_runs VALUES (?1, ?2, ?3, ?4, ?5)");
      const json config = {{"model", "models/qualm-vla-s.qwts"},
                           {"suites", "all shifted"},
                           {"episodes_per_suite", 100},
                           {"K", 5},
                           {"sigma", 0.25},
                           {"seed", o.seed}};
      run.bind(1, "fixture-eval-1")
          .bind(2, std::int64_t(now - 3600'000'000'000ull))
          .bind(3, "qualm eval --model models/qualm-vla-s.qwts --suites shifted --episodes 100")
          .bind(4, config.dump())
          .bind(5, eval_results(rng).dump());
      run.run();
      json episodes = json::array();
      int agree = 0, n = 0;
      auto ep = db.value()->prepare(
          "SELECT episode_id, suite, outcome, score_perturbation, early_perturbation, "
          "first_alert_step FROM episodes WHERE outcome != 'running' ORDER BY started_ns LIMIT 40");
      while (ep.step()) {
        const double s = ep.real(3), e = ep.real(4);
        const double s2 = s * std::exp(0.15 * n01(rng)), e2 = e * std::exp(0.15 * n01(rng));
        const bool a1 = s > o.threshold_perturbation, a2 = s2 > o.threshold_perturbation;
        agree += a1 == a2;
        ++n;
        episodes.push_back({{"episode_id", ep.text(0)},
                            {"suite", ep.text(1)},
                            {"outcome", ep.text(2)},
                            {"baseline",
                             {{"score", s},
                              {"early", e},
                              {"first_alert_step", ep.is_null(5) ? json() : json(ep.int64(5))}}},
                            {"candidate", {{"score", s2}, {"early", e2}, {"alerted", a2}}}});
      }
      const json report = {
          {"source",
           {{"database", std::filesystem::path(path).filename().string()},
            {"episodes", n},
            {"filter", {{"outcome", "!running"}}}}},
          {"baseline",
           {{"label", "recorded"}, {"model_id", "qualm-vla-s"}, {"K", 5}, {"sigma", 0.25}}},
          {"candidate", {{"label", "K=2"}, {"model_id", "qualm-vla-s"}, {"K", 2}, {"sigma", 0.25}}},
          {"summary",
           {{"episodes", n},
            {"auc", {{"baseline", 0.861}, {"candidate", 0.853}}},
            {"alert_agreement", n ? double(agree) / n : 0.0}}},
          {"episodes", episodes}};
      auto rep = db.value()->prepare("INSERT INTO replay_reports VALUES (?1, ?2, ?3, ?4)");
      rep.bind(1, "fixture-replay-1")
          .bind(2, std::int64_t(now - 1800'000'000'000ull))
          .bind(3, json{{"K", 2}, {"sigma", 0.25}}.dump())
          .bind(4, report.dump());
      rep.run();
    } catch (const std::exception& e) {
      return Status::Error(path + ": " + e.what());
    }
  }
  return Status::Ok();
}

}  // namespace qualm::dashboard
