#include "services/dashboard/fixture.hpp"

#include "storage/database.hpp"
#include "storage/writer.hpp"

#include "sim/episode.hpp"
#include "sim/expert.hpp"
#include "sim/scene.hpp"

#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <array>
#include <chrono>
#include <cmath>
#include <deque>
#include <filesystem>
#include <memory>
#include <random>
#include <stdexcept>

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

// A frame as PNG bytes, as the storage service stores a camera's rgb8 image.
std::vector<std::uint8_t> png_of(const sim::Rgb8Image& image) {
  cv::Mat rgb(image.height, image.width, CV_8UC3, const_cast<std::uint8_t*>(image.pixels.data()));
  cv::Mat bgr;
  cv::cvtColor(rgb, bgr, cv::COLOR_RGB2BGR);
  std::vector<std::uint8_t> png;
  if (!cv::imencode(".png", bgr, png, {cv::IMWRITE_PNG_COMPRESSION, 3})) {
    throw std::runtime_error("fixture: cv::imencode could not encode a frame as PNG");
  }
  return png;
}

// The simulated episode behind an episode's frames: the scripted expert drives the
// simulator's world (sim/expert.hpp); a failing episode's actions turn to noise after its
// onset, so its frames show the arm wandering off.
struct FrameSource {
  std::unique_ptr<sim::Episode> episode;
  sim::Expert expert;
  FrameSource(const sim::SceneLibrary& lib, const std::string& suite, int task, std::uint64_t seed,
              int size)
      : expert(seed) {
    // Not every suite has every shift; a combination the scenes lack is shown nominal.
    try {
      episode = std::make_unique<sim::Episode>(lib, suite, task, seed, sim::ObsConfig{size, size});
    } catch (const std::invalid_argument&) {
      episode = std::make_unique<sim::Episode>(lib, suite.substr(0, suite.find('-')), task, seed,
                                               sim::ObsConfig{size, size});
    }
  }
  void advance(int steps, bool wander, std::mt19937_64& rng) {
    std::normal_distribution<float> n01(0, 1);
    for (int i = 0; i < steps; ++i) {
      sim::Action a = expert.act(episode->world());
      if (wander) {
        for (int d = 0; d < 3; ++d) a[std::size_t(d)] = 0.8f * n01(rng);
      }
      episode->step(a);
    }
  }
};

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

// The fused detector's reference (uq/fusion.hpp): each member's episode scores on
// calibration successes, here 100 draws of a log-normal whose 99th percentile is about
// the member's threshold, so a member's running score at its delta has p = 1/101.
struct Reference {
  std::vector<double> scores;  // sorted
  Reference(double delta, std::mt19937_64& rng) {
    std::normal_distribution<double> n01(0, 1);
    for (int i = 0; i < 100; ++i) scores.push_back(0.45 * delta * std::exp(0.3 * n01(rng)));
    std::sort(scores.begin(), scores.end());
  }
  // The conformal p-value of an episode score: (1 + #{reference >= s}) / (n + 1).
  double p(double s) const {
    const auto above = scores.end() - std::lower_bound(scores.begin(), scores.end(), s);
    return double(1 + above) / double(scores.size() + 1);
  }
};

// eval_runs.results in the shape `qualm eval` writes (eval/report.cpp, docs/api.md).
// Without `detectors`, as a run made before the consistency and fused detectors: no
// such keys. Their values draw from `extra`, so the other values do not depend on them.
json eval_results(std::mt19937_64& rng, bool detectors, std::mt19937_64 extra) {
  std::normal_distribution<double> n01(0, 1), e01(0, 1);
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
      // a minus b on the same episodes, full and early, with a one-sided p that a is not
      // better.
      auto paired = [](double af, double bf, double ae, double be) {
        return json{{"diff_full", r3(af - bf)},
                    {"ci_full", {r3(af - bf - 0.04), r3(af - bf + 0.04)}},
                    {"p_full", r3(std::clamp(0.02 * std::exp(-10 * (af - bf)), 0.0001, 1.0))},
                    {"diff_early", r3(ae - be)},
                    {"ci_early", {r3(ae - be - 0.045), r3(ae - be + 0.045)}},
                    {"p_early", r3(std::clamp(0.03 * std::exp(-10 * (ae - be)), 0.0001, 1.0))}};
      };
      table1.push_back({{"suite", name},
                        {"n", n},
                        {"successes", successes},
                        {"success_rate", r3(successes / double(n))},
                        {"sampling", method(sf, se)},
                        {"perturbation", method(pf, pe)},
                        {"paired", paired(pf, sf, pe, se)}});
      if (detectors) {
        const double cf = std::clamp(pf - 0.02 + 0.04 * e01(extra), 0.55, 0.97);
        const double ce = std::clamp(cf - 0.03 + 0.03 * e01(extra), 0.5, 0.95);
        // Fused against the better of the paper's two methods on this row.
        const bool versus_p = pf >= sf;
        const double bf = versus_p ? pf : sf, be = versus_p ? pe : se;
        const double ff = std::clamp(bf + 0.02 + 0.02 * e01(extra), 0.6, 0.99);
        const double fe = std::clamp(be + 0.03 + 0.02 * e01(extra), 0.55, 0.98);
        json& row = table1.back();
        row["consistency"] = method(cf, ce);
        row["fused"] = method(ff, fe);
        row["paired_consistency"] = paired(cf, pf, ce, pe);
        row["paired_fused"] = paired(ff, bf, fe, be);
        row["fused_versus"] = versus_p ? "perturbation" : "sampling";
        roc[name]["consistency"] = roc_points(cf);
        roc[name]["fused"] = roc_points(ff);
      }
      for (int k : {2, 3, 5, 8}) {
        table2.push_back({{"suite", name},
                          {"K", k},
                          {"perturbation_auc", r3(pf - 0.01 + 0.003 * k + 0.01 * n01(rng))},
                          {"sampling_auc", r3(sf - 0.03 + 0.006 * k + 0.01 * n01(rng))},
                          {"perturbation_auc_early", r3(pe - 0.01 + 0.003 * k)},
                          {"sampling_auc_early", r3(se - 0.03 + 0.006 * k)}});
        if (detectors) {  // fused at each K (its members at that K), as qualm eval scores it
          table2.back()["fused_auc"] =
              r3(std::min(0.99, pf + 0.02 + 0.003 * k + 0.01 * e01(extra)));
          table2.back()["fused_auc_early"] = r3(std::min(0.98, pe + 0.03 + 0.003 * k));
        }
      }
      for (double sigma : {0.05, 0.1, 0.25, 0.5, 1.0}) {
        const double drop = 0.12 * std::pow(std::log(sigma / 0.25), 2) / 2.0;
        sweep.push_back({{"suite", name},
                         {"sigma", sigma},
                         {"K", 5},
                         {"auc", r3(pf - drop + 0.01 * n01(rng))},
                         {"auc_early", r3(pe - drop + 0.01 * n01(rng))}});
        if (detectors) {
          sweep.back()["fused_auc"] =
              r3(std::min(0.99, pf + 0.02 - 0.6 * drop + 0.01 * e01(extra)));
        }
      }
      roc[name]["perturbation"] = roc_points(pf);
      roc[name]["sampling"] = roc_points(sf);
    }
  }
  // `qualm eval` closes Table I with every episode pooled (eval/report.cpp); not a suite.
  json pooled = table1[0];
  pooled["suite"] = "pooled";
  pooled["n"] = 100 * int(table1.size());
  table1.push_back(pooled);
  json conformal = json::array();
  struct Conformal {
    const char* method;
    double tpr, delta, detection_time;  // delta at alpha = 0.2 (the fused one is -ln alpha)
  };
  for (const Conformal m :
       {Conformal{"perturbation", 0.62, 0.014, 0.41}, Conformal{"sampling", 0.48, 0.022, 0.55},
        Conformal{"consistency", 0.58, 0.017, 0.44}, Conformal{"fused", 0.66, 0, 0.37}}) {
    const std::string method = m.method;
    if (!detectors && (method == "consistency" || method == "fused")) continue;
    for (double alpha : {0.05, 0.1, 0.2}) {
      const double tpr = m.tpr + 0.8 * alpha, tnr = 1 - alpha * 0.9;
      const double delta = method == "fused" ? std::round(-std::log(alpha) * 1e4) / 1e4
                                             : r3(m.delta * (1.2 - alpha));
      conformal.push_back({{"method", method},
                           {"alpha", alpha},
                           {"delta", delta},
                           {"n_calibration", 50},
                           {"note", ""},
                           {"heldout_false_alarm", r3(alpha * 0.9)},
                           {"heldout_n", 50},
                           {"pooled",
                            {{"tpr", r3(tpr)},
                             {"tnr", r3(tnr)},
                             {"balanced_accuracy", r3((tpr + tnr) / 2)},
                             {"median_detection_time", m.detection_time}}},
                           {"by_suite", json::object()}});
    }
  }
  json results = {{"K", 5},
                  {"sigma", 0.25},
                  {"table1", table1},
                  {"table2", table2},
                  {"sigma_sweep", sweep},
                  {"roc", roc},
                  {"conformal", conformal}};
  if (detectors) results["fusion"] = "bonferroni";
  return results;
}

}  // namespace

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
  std::unique_ptr<sim::SceneLibrary> scenes;
  if (o.frame_every > 0) {
    try {
      scenes = std::make_unique<sim::SceneLibrary>(sim::default_scene_directory());
    } catch (const std::exception& e) {
      return Status::Error(std::string("fixture: the simulator's scenes: ") + e.what());
    }
  }
  std::mt19937_64 rng(o.seed);
  std::uniform_real_distribution<double> u01(0, 1);
  std::normal_distribution<double> n01(0, 1);

  const std::uint64_t spacing = 45'000'000'000ull;  // between episode starts (any robot)
  const std::uint64_t now = std::uint64_t(std::chrono::duration_cast<std::chrono::nanoseconds>(
                                              std::chrono::system_clock::now().time_since_epoch())
                                              .count());
  const std::uint64_t t0 = o.t0_ns ? o.t0_ns : now - std::uint64_t(o.episodes) * spacing;
  const int max_steps = 4 * o.max_queries;
  std::mt19937_64 reference_rng(o.seed + 17);
  const std::array<Reference, 3> refs = {Reference(o.threshold_perturbation, reference_rng),
                                         Reference(o.threshold_sampling, reference_rng),
                                         Reference(o.threshold_consistency, reference_rng)};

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
    const std::uint64_t seed = rng() % 100000;
    std::unique_ptr<FrameSource> frames;
    if (o.frame_every > 0) {
      frames = std::make_unique<FrameSource>(*scenes, suite, task, seed, o.frame_size);
      instruction = frames->episode->instruction();
    }
    writer.put(EpisodeStartRecord{episode, robot, suite, shift, task, seed, instruction, max_steps,
                                  "qualm-vla-s", started});

    int queries =
        failing ? o.max_queries
                : o.min_queries + int(rng() % std::uint64_t(o.max_queries - o.min_queries + 1));
    if (running) queries = std::max(3, queries / 2);
    const double onset = 0.25 + 0.35 * u01(rng);  // fraction of the episode
    const double base = 0.003 + 0.002 * u01(rng);

    std::deque<double> wp, ws, wc;
    double mp = 0, ms = 0, mc = 0;
    bool ap = false, as = false, ac = false, af = false;
    // The consistency and fused scores draw from their own stream, so the fixture's other
    // values (and the tests that know them) do not depend on them.
    std::mt19937_64 extra(o.seed * 1'000'003 + std::uint64_t(i));
    std::normal_distribution<double> e01(0, 1);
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
      // Consistency: the overlap of two consecutive chunks, so none at the first query.
      bool first_c = false;
      if (q > 0) {
        const double uc = 1.3 * base * (1 + 0.12 * over) * std::exp(0.4 * e01(extra));
        s.consistency = {.valid = true, .chunk = uc, .window = window(wc, uc)};
        mc = std::max(mc, s.consistency.window);
        s.consistency.running_max = mc;
        s.consistency.threshold = o.threshold_consistency;
        first_c = !ac && s.consistency.window > o.threshold_consistency;
        ac = ac || first_c;
        s.consistency.alert = ac;
      }
      // Fused (Bonferroni over its three members; one not scored yet has p = 1):
      // f = -ln(min(1, M * min p)), never falling as the members' running scores only rise.
      const double min_p = std::min({refs[0].p(mp), refs[1].p(ms), q > 0 ? refs[2].p(mc) : 1.0});
      const double f = -std::log(std::min(1.0, 3 * min_p));
      const double threshold_f = -std::log(o.alpha_fused);
      const bool first_f = !af && f > threshold_f;
      af = af || first_f;
      s.fused = {.valid = true,
                 .chunk = f,
                 .window = f,
                 .running_max = f,
                 .threshold = threshold_f,
                 .alert = af};
      writer.put(s);
      if (first_p)
        writer.put(AlertRecord{episode, robot, "perturbation", s.step, s.perturbation.window,
                               o.threshold_perturbation, 0.1, s.stamp_ns});
      if (first_s)
        writer.put(AlertRecord{episode, robot, "sampling", s.step, s.sampling.window,
                               o.threshold_sampling, 0.1, s.stamp_ns});
      if (first_c)
        writer.put(AlertRecord{episode, robot, "consistency", s.step, s.consistency.window,
                               o.threshold_consistency, 0.1, s.stamp_ns});
      if (first_f)
        writer.put(AlertRecord{episode, robot, "fused", s.step, f, threshold_f, o.alpha_fused,
                               s.stamp_ns});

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
        const sim::Observation& seen = frames->episode->observation();
        for (bool wrist : {false, true}) {
          FrameRecord f;
          f.camera = wrist ? "wrist" : "agentview";
          f.width = f.height = o.frame_size;
          f.png = png_of(wrist ? seen.wrist : seen.agentview);
          obs.frames.push_back(std::move(f));
        }
        writer.put(std::move(obs));
      }
      if (frames) frames->advance(4, failing && t > onset, rng);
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
          .bind(5, eval_results(rng, true, std::mt19937_64(o.seed + 29)).dump());
      run.run();
      // An earlier run of the same suites, for the page's comparison of two runs, made
      // before the consistency and fused detectors (its results lack their keys).
      json earlier = config;
      earlier["K"] = 3;
      run.reset();
      run.bind(1, "fixture-eval-0")
          .bind(2, std::int64_t(now - 7200'000'000'000ull))
          .bind(3,
                "qualm eval --model models/qualm-vla-s.qwts --suites shifted --episodes 100 --K 3")
          .bind(4, earlier.dump())
          .bind(5, eval_results(rng, false, std::mt19937_64(o.seed + 31)).dump());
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
