// `qualm eval`: the paper's evaluation on Qualm's simulator. `run` rolls a model out on
// suites with every detector on the same rollouts (resumable, episodes in parallel; with
// `--shard I/N` one machine's part of the run), `merge` joins the shards' directories;
// `report` turns a run into Table I / Table II / the sigma sweep / conformal alert
// metrics (text, results.json, episodes.csv, and the database); `calibrate` writes the
// alert thresholds file the uncertainty service loads.
#include "base/progress.hpp"
#include "base/time.hpp"
#include "eval/report.hpp"
#include "eval/runner.hpp"
#include "eval/shard.hpp"
#include "install/paths.hpp"
#include "model/build_info.hpp"
#include "model/layers.hpp"
#include "storage/database.hpp"
#include "tools/qualm/verbs.hpp"
#include "uq/calibration.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <map>
#include <memory>
#include <optional>
#include <set>
#include <sstream>

namespace qualm::tools {
namespace {

namespace fs = std::filesystem;

struct RunOptions {
  std::string model_path = install::deployed_model_file();
  std::vector<std::string> suites{"goal"};
  int episodes = 200;
  bool quick = false;
  int K = 5;
  float sigma = 0.25f;
  std::vector<float> extra_sigmas;
  std::string head;  // default: flow if the model has it
  int site_begin = 0, site_end = -1;
  int open_loop = 4;
  int consistency_window = 1;
  float start_noise = model::kDeployedStartNoise;
  float sampled_start_noise = 1.0f;
  int threads = 2;
  std::string seeds = "test";
  std::string out;
  std::string db;
  std::string run_id;  // default: --out's basename
  bool replace = false;
  bool quiet = false;
  std::string scenes;
  std::string shard;  // "I/N"; empty: the whole run
};

std::string fmt(double v, const char* f = "%.3f") {
  if (!std::isfinite(v)) return "  -  ";
  char buf[32];
  std::snprintf(buf, sizeof buf, f, v);
  return buf;
}

std::string members_text(const std::vector<eval::EpisodeOutcome>& episodes) {
  std::string text;
  for (const auto& m : eval::fusion_members(episodes)) text += (text.empty() ? "" : ", ") + m;
  return text;
}

// The paper's statistic: the mean over the suites (not the pooled row) of each method's
// per-suite AUC.
void print_suite_means(const std::vector<eval::SuiteRow>& rows) {
  double sum[4][2] = {}, count = 0;
  for (const auto& r : rows) {
    if (r.suite == "pooled") continue;
    const eval::MethodSummary* m[4] = {&r.perturbation, &r.sampling, &r.consistency, &r.fused};
    for (int i = 0; i < 4; ++i) {
      sum[i][0] += m[i]->full.auc;
      sum[i][1] += m[i]->early.auc;
    }
    ++count;
  }
  if (count < 2) return;
  std::printf("%-30s", "mean over suites, full/early:");
  const char* names[4] = {"perturbation", "sampling", "consistency", "fused"};
  for (int i = 0; i < 4; ++i)
    std::printf("  %s %s/%s", names[i], fmt(sum[i][0] / count).c_str(),
                fmt(sum[i][1] / count).c_str());
  std::printf("\n");
}

void print_report(const std::vector<eval::EpisodeOutcome>& episodes, const eval::ReportConfig& rc,
                  const std::vector<eval::ConformalRow>& conformal) {
  std::printf("\nTable I (K=%d, sigma=%g): failure-detection AUC, 95%% bootstrap CI\n", rc.K,
              rc.sigma);
  std::printf("%-16s %5s %7s | %-22s %-22s | %-22s %-22s | %s\n", "suite", "n", "succ%",
              "sampling full", "sampling early", "perturb. full", "perturb. early",
              "pert-samp full [CI]");
  auto cell = [](const eval::AucSummary& a) {
    return fmt(a.auc) + " [" + fmt(a.ci.low, "%.2f") + "," + fmt(a.ci.high, "%.2f") + "]";
  };
  // No difference (one class only, or no sampled chunks: the L1 head) has no CI either.
  auto difference = [](const uq::PairedAucComparison& p) -> std::string {
    if (!std::isfinite(p.difference)) return "  -";
    return fmt(p.difference, "%+.3f") + " [" + fmt(p.difference_ci.low, "%+.2f") + "," +
           fmt(p.difference_ci.high, "%+.2f") + "]";
  };
  const auto rows = eval::table1(episodes, rc);
  for (const auto& r : rows) {
    std::printf("%-16s %5d %6.1f%% | %-22s %-22s | %-22s %-22s | %s\n", r.suite.c_str(), r.episodes,
                100 * r.success_rate, cell(r.sampling.full).c_str(), cell(r.sampling.early).c_str(),
                cell(r.perturbation.full).c_str(), cell(r.perturbation.early).c_str(),
                difference(r.paired_full).c_str());
  }
  // Consistency in a block of its own below, on the same rows: one line of seven AUC
  // columns would not fit a terminal. Not shown for runs made before the detector.
  const bool consistency = std::any_of(rows.begin(), rows.end(), [](const eval::SuiteRow& r) {
    return !std::isnan(r.consistency.full.auc);
  });
  if (consistency) {
    std::printf("\n%-16s %5s %7s | %-22s %-22s | %-22s %s\n", "suite", "n", "succ%",
                "consistency full", "consistency early", "cons-pert full [CI]",
                "cons-pert early [CI]");
    for (const auto& r : rows) {
      std::printf("%-16s %5d %6.1f%% | %-22s %-22s | %-22s %s\n", r.suite.c_str(), r.episodes,
                  100 * r.success_rate, cell(r.consistency.full).c_str(),
                  cell(r.consistency.early).c_str(), difference(r.consistency_full).c_str(),
                  difference(r.consistency_early).c_str());
    }
  }
  const bool fused = std::any_of(rows.begin(), rows.end(), [](const eval::SuiteRow& r) {
    return !std::isnan(r.fused.full.auc);
  });
  if (fused) {
    std::printf("\nFused (%s over %s; references: the calibration run's successes)\n",
                uq::to_string(rc.fusion).c_str(), members_text(episodes).c_str());
    std::printf("%-16s %5s %7s | %-22s %-22s | %-13s %-22s %s\n", "suite", "n", "succ%",
                "fused full", "fused early", "versus", "fused-best full [CI]",
                "fused-best early [CI]");
    for (const auto& r : rows) {
      std::printf("%-16s %5d %6.1f%% | %-22s %-22s | %-13s %-22s %s\n", r.suite.c_str(), r.episodes,
                  100 * r.success_rate, cell(r.fused.full).c_str(), cell(r.fused.early).c_str(),
                  r.fused_versus.c_str(), difference(r.fused_full).c_str(),
                  difference(r.fused_early).c_str());
    }
    print_suite_means(rows);
  }
  const auto ks = eval::ks_of(episodes);
  if (ks.size() > 1) {
    std::printf("\nTable II: full AUC against K (all episodes of each suite)\n%-16s", "suite / K");
    for (int k : ks) std::printf("   pert K=%d samp K=%d fuse K=%d", k, k, k);
    std::printf("\n");
    std::map<std::string, std::vector<eval::EpisodeOutcome>> by_suite;
    for (const auto& e : episodes) by_suite[e.spec.suite].push_back(e);
    for (const auto& [suite, list] : by_suite) {
      std::printf("%-16s", suite.c_str());
      for (int k : ks) {
        std::printf("   %8s %8s %8s",
                    fmt(eval::method_auc(list, "perturbation", k, rc.sigma)).c_str(),
                    fmt(eval::method_auc(list, "sampling", k, 0)).c_str(),
                    fmt(eval::method_auc(list, "fused", k, rc.sigma)).c_str());
      }
      std::printf("\n");
    }
  }
  const auto sigmas = eval::sigmas_of(episodes);
  if (sigmas.size() > 1) {
    std::printf("\nSigma sweep (Figure 3): perturbation full AUC at K=%d\n%-16s", rc.K,
                "suite / sigma");
    for (float s : sigmas) std::printf(" %7g", s);
    std::printf("\n");
    std::map<std::string, std::vector<eval::EpisodeOutcome>> by_suite;
    for (const auto& e : episodes) by_suite[e.spec.suite].push_back(e);
    for (const auto& [suite, list] : by_suite) {
      std::printf("%-16s", suite.c_str());
      for (float s : sigmas)
        std::printf(" %7s", fmt(eval::method_auc(list, "perturbation", rc.K, s)).c_str());
      std::printf("\n");
      if (std::isnan(eval::method_auc(list, "fused", rc.K, rc.sigma))) continue;
      std::printf("%-16s", "  fused");
      for (float s : sigmas)
        std::printf(" %7s", fmt(eval::method_auc(list, "fused", rc.K, s)).c_str());
      std::printf("\n");
    }
  }
  if (!conformal.empty()) {
    std::printf(
        "\nConformal alerts (thresholds from nominal successes, even seeds; false alarms on odd "
        "seeds)\n");
    std::printf("%-13s %5s %10s %5s %12s | %6s %6s %6s %8s\n", "method", "alpha", "delta", "N",
                "heldout FAR", "TPR", "TNR", "balacc", "det.time");
    for (const auto& r : conformal) {
      std::printf("%-13s %5.2f %10s %5d %7s (n=%d) | %6s %6s %6s %8s\n", r.method.c_str(), r.alpha,
                  fmt(r.threshold.delta, "%.3g").c_str(), r.threshold.n,
                  fmt(r.heldout_false_alarm).c_str(), r.heldout_n, fmt(r.pooled.tpr).c_str(),
                  fmt(r.pooled.tnr).c_str(), fmt(r.pooled.balanced_accuracy).c_str(),
                  fmt(r.pooled.median_detection_time, "%.2f").c_str());
      if (!r.threshold.finite) std::printf("    note: %s\n", r.threshold.note.c_str());
    }
  }
  std::fflush(stdout);
}

// Throws UsageError when `run_id` is in the database already as another run (other
// settings) and `replace` is off: eval_runs is keyed by id, and a second run of the same
// name would silently take the first one's place. The same run stored again (resumed,
// same settings) replaces its earlier, shorter self.
void check_run_id(storage::Database& d, const std::string& db_path, const std::string& run_id,
                  const nlohmann::json& config, bool replace) {
  auto st = d.prepare("SELECT created_ns, config FROM eval_runs WHERE run_id = ?1");
  st.bind(1, run_id);
  if (!st.step() || replace) return;
  nlohmann::json stored;
  try {
    stored = nlohmann::json::parse(st.text(1));
  } catch (const std::exception&) {
  }
  if (stored == config) return;
  throw UsageError("run '" + run_id + "' is in " + db_path + " already (stored " +
                   base::format_time(st.int64(0)) +
                   ", other settings); name this one with --run-id, or --replace it");
}

void store_in_db(const std::string& db_path, const std::string& run_id,
                 const nlohmann::json& config, const nlohmann::json& results,
                 const std::vector<eval::EpisodeOutcome>& episodes, bool replace) {
  auto db = storage::Database::open(db_path);
  if (!db.ok()) throw UsageError(db.status().message());
  auto& d = *db.value();
  check_run_id(d, db_path, run_id, config, replace);
  d.exec("BEGIN");
  auto run = d.prepare("INSERT OR REPLACE INTO eval_runs VALUES (?1, ?2, ?3, ?4, ?5)");
  const auto now = std::chrono::duration_cast<std::chrono::nanoseconds>(
                       std::chrono::system_clock::now().time_since_epoch())
                       .count();
  run.bind(1, run_id)
      .bind(2, std::int64_t(now))
      .bind(3, config.value("command", ""))
      .bind(4, config.dump());
  run.bind(5, results.dump());
  run.run();
  auto ep = d.prepare(
      "INSERT OR REPLACE INTO eval_episodes VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, "
      "?12, ?13, ?14, "
      "?15)");
  for (const auto& e : episodes) {
    const auto dash = e.spec.suite.find('-');
    for (const auto& s : e.scores) {
      ep.bind(1, run_id).bind(2, e.spec.key()).bind(3, e.spec.suite.substr(0, dash));
      ep.bind(4, dash == std::string::npos ? std::string() : e.spec.suite.substr(dash + 1));
      ep.bind(5, e.spec.task).bind(6, e.spec.seed).bind(7, int(e.success)).bind(8, e.length);
      ep.bind(9, e.max_steps).bind(10, s.method).bind(11, s.K).bind(12, double(s.sigma));
      ep.bind(13, s.full).bind(14, s.early).bind_null(15);
      ep.run();
    }
  }
  d.exec("COMMIT");
  std::fprintf(stderr, "qualm eval: stored run '%s' in %s\n", run_id.c_str(), db_path.c_str());
}

// Every episode of a run, in the order its episodes.jsonl and tables use: suite by suite,
// tasks and seeds spread evenly. A shard takes every N-th of them (eval/shard.hpp).
std::vector<eval::EpisodeSpec> run_specs(const sim::SceneLibrary& library,
                                         const std::vector<std::string>& suites, int episodes,
                                         const std::string& seeds) {
  std::vector<eval::EpisodeSpec> specs;
  const auto base = seeds == "test" ? eval::kTestSeedBase : eval::kCalibrationSeedBase;
  for (const auto& suite : suites) {
    try {
      for (auto& s : eval::spread_episodes(library, suite, episodes, base)) specs.push_back(s);
    } catch (const std::exception& e) {
      throw UsageError("suite '" + suite + "': " + e.what());
    }
  }
  return specs;
}

void run(RunOptions o) {
  if (o.out.empty()) throw UsageError("--out DIR is required (where the run's episodes are kept)");
  if (o.quick) o.episodes = std::min(o.episodes, 30);
  if (o.seeds != "test" && o.seeds != "calibration")
    throw UsageError("--seeds must be test or calibration");
  std::optional<eval::Shard> shard;
  if (!o.shard.empty()) {
    try {
      shard = eval::parse_shard(o.shard);
    } catch (const std::invalid_argument& e) {
      throw UsageError("--shard " + o.shard + ": " + e.what());
    }
    if (!o.db.empty())
      throw UsageError(
          "--db with --shard: a shard is a part of a run, the database keeps whole runs; store "
          "the merged run (qualm eval merge --db)");
  }
  model::Weights weights;
  try {
    weights = model::Weights::load(o.model_path);
  } catch (const std::exception& e) {
    throw UsageError(e.what());
  }
  sim::SceneLibrary library(o.scenes.empty() ? sim::default_scene_directory() : o.scenes);
  eval::RolloutConfig rc;
  const std::string head = o.head.empty() ? (weights.config.flow_head ? "flow" : "l1") : o.head;
  rc.head = model::parse_head(head);
  rc.K = o.K;
  rc.sigma = o.sigma;
  for (const float v : o.extra_sigmas)
    if (std::abs(v - o.sigma) > 1e-6f) rc.extra_sigmas.push_back(v);
  rc.site_begin = o.site_begin;
  rc.site_end = o.site_end;
  rc.open_loop = o.open_loop;
  rc.consistency_window = o.consistency_window;
  rc.start_noise_scale = o.start_noise;
  rc.sampled_start_noise_scale = o.sampled_start_noise;
  rc.image_size = weights.config.image_size;

  std::vector<eval::EpisodeSpec> specs = run_specs(library, o.suites, o.episodes, o.seeds);
  const std::size_t run_size = specs.size();
  if (shard) specs = eval::shard_specs(specs, *shard);
  fs::create_directories(o.out);
  nlohmann::json config = {{"model", o.model_path},
                           {"head", head},
                           {"suites", o.suites},
                           {"episodes", o.episodes},
                           {"K", o.K},
                           {"sigma", o.sigma},
                           {"extra_sigmas", rc.extra_sigmas},
                           {"open_loop", o.open_loop},
                           {"seeds", o.seeds},
                           {"window", rc.window},
                           {"consistency_window", rc.consistency_window},
                           {"site_begin", o.site_begin},
                           {"site_end", o.site_end}};
  // Absent means 1 (run directories made before the option).
  if (o.start_noise != 1.0f) config["start_noise"] = o.start_noise;
  if (o.sampled_start_noise != 1.0f) config["sampled_start_noise"] = o.sampled_start_noise;
  // The scene files' digest per suite: a resumed run must not mix episodes of two
  // versions of a suite.
  nlohmann::json scenes = nlohmann::json::object();
  for (const auto& suite : o.suites) scenes[suite] = library.digest(suite);
  config["scenes"] = scenes;
  // A shard's run.json says which, so a resume of it stays that shard and `eval merge`
  // finds the run's shards (absent: the whole run).
  if (shard) config["shard"] = {{"index", shard->index}, {"count", shard->count}};
  // The build: episodes are bit-identical across runs only on the same instruction set
  // and model thread count (model/build_info.hpp). Not a setting: a run resumed on
  // another machine goes on, with a warning, since its figures still hold to rounding.
  const nlohmann::json build = {{"build_isa", model::build_isa()},
                                {"cpu_model", model::cpu_model()},
                                {"model_threads", model::threads()}};
  const std::string config_path = (fs::path(o.out) / "run.json").string();
  if (fs::exists(config_path)) {
    std::ifstream in(config_path);
    auto previous = nlohmann::json::parse(in);
    const nlohmann::json previous_build = previous.value("build", nlohmann::json());
    previous.erase("build");
    if (!previous_build.is_null() &&
        (previous_build.value("build_isa", "") != build["build_isa"] ||
         previous_build.value("model_threads", 0) != build["model_threads"])) {
      std::fprintf(stderr,
                   "qualm eval: warning: %s was started on %s with %d model thread(s); this "
                   "build is %s with %d: the episodes run here round differently (results agree "
                   "to rounding, not bit for bit)\n",
                   config_path.c_str(), previous_build.value("build_isa", "?").c_str(),
                   previous_build.value("model_threads", 0),
                   build["build_isa"].get<std::string>().c_str(), model::threads());
    }
    // The settings first (a run.json made before digests has none to compare), then the
    // scene files.
    const bool has_digests = previous.contains("scenes");
    const nlohmann::json previous_scenes = has_digests ? previous["scenes"] : scenes;
    previous["scenes"] = scenes;
    if (const auto d = eval::first_difference(previous, config)) {
      throw UsageError(o.out + " holds a run with other settings (" + config_path + ": '" +
                       d->path + "' is " + d->a + " there, " + d->b +
                       " here); use another --out or delete it");
    }
    if (previous_scenes != scenes) {
      std::string changed;
      for (const auto& [suite, digest] : scenes.items())
        if (previous_scenes.value(suite, "") != digest) changed += " " + suite;
      throw UsageError(o.out + " was started with other scene files for" + changed + " (" +
                       config_path + "); its episodes would mix two versions of the suite. " +
                       "Use another --out or delete it");
    }
    if (!has_digests)
      std::fprintf(stderr,
                   "qualm eval: warning: %s predates scene digests; resuming it assumes the "
                   "scene files are the ones it started with\n",
                   config_path.c_str());
  } else {
    nlohmann::json written = config;
    written["build"] = build;
    std::ofstream(config_path) << written.dump(2) << "\n";
  }
  const std::string which = shard ? "shard " + shard->text() + ": " + std::to_string(specs.size()) +
                                        " of " + std::to_string(run_size) + " episodes"
                                  : std::to_string(specs.size()) + " episodes";
  std::fprintf(stderr, "qualm eval: %s (%s head, K=%d, sigma=%g%s) on %d threads into %s\n",
               which.c_str(), head.c_str(), o.K, o.sigma, rc.extra_sigmas.empty() ? "" : " + sweep",
               o.threads, o.out.c_str());
  // Refused before the rollouts, not after them: a clash of run ids costs nothing yet.
  const std::string run_id = o.run_id.empty() ? fs::path(o.out).filename().string() : o.run_id;
  if (!o.db.empty() && fs::exists(o.db)) {
    auto db = storage::Database::open(o.db);
    if (!db.ok()) throw UsageError(db.status().message());
    check_run_id(*db.value(), o.db, run_id, config, o.replace);
  }
  int successes = 0, counted = 0;
  std::unique_ptr<base::Progress> progress;  // made at the first episode: it knows `already`
  const auto outcomes = eval::run_episodes(
      weights, library, specs, rc, o.threads, (fs::path(o.out) / "episodes.jsonl").string(),
      [&](const eval::RunProgress& p) {
        if (!progress)
          progress = std::make_unique<base::Progress>(
              "qualm eval", p.total, base::ProgressOptions{.quiet = o.quiet}, p.done - 1);
        successes += p.last->success;
        ++counted;
        char note[96];
        std::snprintf(note, sizeof note, "%s %s, success %d/%d, %.1f s/episode",
                      p.last->spec.suite.c_str(), p.last->success ? "ok" : "FAIL", successes,
                      counted, p.last->seconds);
        progress->advance(1, note);
      });
  if (progress) progress->finish();
  if (outcomes.empty()) {  // a shard of a run with fewer episodes than shards
    std::fprintf(stderr, "qualm eval: shard %s of %zu episodes has none; nothing to report\n",
                 shard ? shard->text().c_str() : "", run_size);
    return;
  }
  eval::ReportConfig report;
  report.K = o.K;
  report.sigma = o.sigma;
  print_report(outcomes, report, {});
  const auto results = eval::results_json(outcomes, report);
  std::ofstream(fs::path(o.out) / "results.json") << results.dump(2) << "\n";
  eval::write_csv((fs::path(o.out) / "episodes.csv").string(), outcomes);
  std::fprintf(stderr, "qualm eval: wrote %s/results.json and %s/episodes.csv\n", o.out.c_str(),
               o.out.c_str());
  if (!o.db.empty()) store_in_db(o.db, run_id, config, results, outcomes, o.replace);
}

struct MergeOptions {
  std::vector<std::string> shards;
  std::string out;
  std::string scenes;
  std::string db;
  std::string run_id;  // default: --out's basename
  bool replace = false;
  bool quiet = false;
};

// One shard's run directory: its run.json without "shard" and "build", and which shard.
struct ShardRun {
  std::string dir;
  nlohmann::json config;
  nlohmann::json build;
  eval::Shard shard;
};

ShardRun read_shard(const std::string& dir) {
  const auto path = fs::path(dir) / "run.json";
  if (!fs::exists(path)) throw UsageError(dir + ": no run.json (not a qualm eval run directory)");
  ShardRun s{dir, {}, {}, {}};
  try {
    std::ifstream in(path);
    s.config = nlohmann::json::parse(in);
    if (!s.config.is_object()) throw std::runtime_error("not a JSON object");
    if (!s.config.contains("shard"))
      throw UsageError(dir +
                       " is not a shard: its run.json has no \"shard\" (run without "
                       "--shard); a whole run needs no merge");
    s.shard.index = s.config["shard"].at("index").get<int>();
    s.shard.count = s.config["shard"].at("count").get<int>();
  } catch (const UsageError&) {
    throw;
  } catch (const std::exception& e) {
    throw UsageError(path.string() + ": " + e.what());
  }
  if (s.shard.count < 1 || s.shard.index < 0 || s.shard.index >= s.shard.count)
    throw UsageError(path.string() + ": shard " + s.shard.text() + " is not a valid shard");
  s.build = s.config.value("build", nlohmann::json());
  s.config.erase("shard");
  s.config.erase("build");
  return s;
}

// Throws UsageError unless `shards` are all N shards of one run, each once.
void check_shards_of_one_run(const std::vector<ShardRun>& shards) {
  const ShardRun& first = shards.front();
  for (const auto& s : shards) {
    if (s.shard.count != first.shard.count)
      throw UsageError("the shards split the run differently: " + first.dir + " is shard " +
                       first.shard.text() + ", " + s.dir + " is shard " + s.shard.text());
    if (const auto d = eval::first_difference(first.config, s.config))
      throw UsageError("the shards are not of one run: '" + d->path + "' is " + d->a + " in " +
                       first.dir + " but " + d->b + " in " + s.dir);
  }
  std::map<int, const ShardRun*> by_index;
  for (const auto& s : shards) {
    const auto [at, fresh] = by_index.emplace(s.shard.index, &s);
    if (!fresh)
      throw UsageError("shard " + s.shard.text() + " given twice: " + at->second->dir + " and " +
                       s.dir);
  }
  std::string missing;
  for (int i = 0; i < first.shard.count; ++i)
    if (!by_index.count(i))
      missing += (missing.empty() ? "" : ", ") + eval::Shard{i, first.shard.count}.text();
  if (!missing.empty())
    throw UsageError("missing shard" + std::string(missing.find(',') == missing.npos ? " " : "s ") +
                     missing + " of the run (given " + std::to_string(shards.size()) + " of " +
                     std::to_string(first.shard.count) + ")");
  for (const auto& s : shards) {
    if (s.build != first.build)
      std::fprintf(stderr,
                   "qualm eval: warning: %s and %s were run by other builds (%s; %s): their "
                   "episodes agree to rounding, not bit for bit, with an unsharded run's\n",
                   first.dir.c_str(), s.dir.c_str(), first.build.dump().c_str(),
                   s.build.dump().c_str());
  }
}

void merge(const MergeOptions& o) {
  std::vector<ShardRun> shards;
  for (const auto& dir : o.shards) shards.push_back(read_shard(dir));
  for (const auto& s : shards) {
    if (fs::exists(o.out) && fs::equivalent(o.out, s.dir))
      throw UsageError("--out " + o.out + " is one of the shards; merge into another directory");
  }
  if (fs::exists(fs::path(o.out) / "run.json") || fs::exists(fs::path(o.out) / "episodes.jsonl"))
    throw UsageError(o.out + " holds a run already; use another --out or delete it");
  check_shards_of_one_run(shards);
  std::sort(shards.begin(), shards.end(),
            [](const ShardRun& a, const ShardRun& b) { return a.shard.index < b.shard.index; });
  const nlohmann::json& config = shards.front().config;

  // The run's specs, made as `eval run` made them, from the scene files the shards used.
  std::unique_ptr<sim::SceneLibrary> library;
  try {
    library = std::make_unique<sim::SceneLibrary>(o.scenes.empty() ? sim::default_scene_directory()
                                                                   : o.scenes);
  } catch (const std::exception& e) {
    throw UsageError(e.what());
  }
  std::vector<std::string> suites;
  int episodes = 0;
  std::string seeds;
  try {
    suites = config.at("suites").get<std::vector<std::string>>();
    episodes = config.at("episodes").get<int>();
    seeds = config.at("seeds").get<std::string>();
  } catch (const std::exception& e) {
    throw UsageError(shards.front().dir + "/run.json: " + e.what());
  }
  const auto recorded = config.value("scenes", nlohmann::json::object());
  for (const auto& suite : suites) {
    if (recorded.contains(suite) && recorded[suite] != library->digest(suite))
      throw UsageError("the scene files of suite '" + suite + "' are not those the shards ran " +
                       "with; pass their directory with --scenes");
  }
  const auto specs = run_specs(*library, suites, episodes, seeds);

  // Each shard's episodes, checked against its slice of the specs. The lines are kept as
  // the shard wrote them: the merged episodes.jsonl holds the same bytes.
  std::map<std::string, std::pair<std::string, eval::EpisodeOutcome>> done;
  base::Progress progress("qualm eval merge", std::int64_t(shards.size()),
                          base::ProgressOptions{.quiet = o.quiet});
  for (const auto& s : shards) {
    const auto slice = eval::shard_specs(specs, s.shard);
    std::set<std::string> wanted;
    for (const auto& spec : slice) wanted.insert(spec.key());
    std::map<std::string, std::pair<std::string, eval::EpisodeOutcome>> got;
    std::ifstream in(fs::path(s.dir) / "episodes.jsonl");
    std::string line;
    while (std::getline(in, line)) {
      if (line.empty()) continue;
      eval::EpisodeOutcome outcome;
      try {
        outcome = eval::outcome_from_json(nlohmann::json::parse(line));
      } catch (const std::exception&) {
        continue;  // a partial last line of a killed shard: that episode is missing
      }
      const std::string key = outcome.spec.key();
      if (!wanted.count(key))
        throw UsageError(s.dir + " holds episode " + key + ", which is not of shard " +
                         s.shard.text());
      got[key] = {line, std::move(outcome)};
    }
    if (got.size() < slice.size()) {
      std::string first_missing;
      for (const auto& spec : slice)
        if (!got.count(spec.key())) {
          first_missing = spec.key();
          break;
        }
      throw UsageError("shard " + s.shard.text() + " (" + s.dir +
                       ") is incomplete: " + std::to_string(got.size()) + " of its " +
                       std::to_string(slice.size()) + " episodes (first missing: " + first_missing +
                       "); finish it with its qualm eval run --shard " + s.shard.text() +
                       " command, which resumes");
    }
    progress.advance(1,
                     "shard " + s.shard.text() + ": " + std::to_string(got.size()) + " episodes");
    done.merge(got);
  }
  progress.finish();

  // What the unsharded run writes: run.json (its settings and the first shard's build),
  // episodes.jsonl in spec order, the report, results.json and episodes.csv.
  fs::create_directories(o.out);
  nlohmann::json written = config;
  written["build"] = shards.front().build;
  std::ofstream(fs::path(o.out) / "run.json") << written.dump(2) << "\n";
  std::vector<eval::EpisodeOutcome> outcomes;
  {
    std::ofstream out(fs::path(o.out) / "episodes.jsonl");
    for (const auto& spec : specs) {
      auto& [line, outcome] = done.at(spec.key());
      out << line << '\n';
      outcomes.push_back(std::move(outcome));
    }
    if (!out) throw std::runtime_error("cannot write " + o.out + "/episodes.jsonl");
  }
  std::fprintf(stderr, "qualm eval: merged %zu shards, %zu episodes into %s\n", shards.size(),
               outcomes.size(), o.out.c_str());
  if (outcomes.empty()) return;
  eval::ReportConfig report;
  report.K = config.value("K", 5);
  report.sigma = config.value("sigma", 0.25f);
  print_report(outcomes, report, {});
  const auto results = eval::results_json(outcomes, report);
  std::ofstream(fs::path(o.out) / "results.json") << results.dump(2) << "\n";
  eval::write_csv((fs::path(o.out) / "episodes.csv").string(), outcomes);
  std::fprintf(stderr, "qualm eval: wrote %s/results.json and %s/episodes.csv\n", o.out.c_str(),
               o.out.c_str());
  if (!o.db.empty()) {
    const std::string run_id = o.run_id.empty() ? fs::path(o.out).filename().string() : o.run_id;
    store_in_db(o.db, run_id, config, results, outcomes, o.replace);
  }
}

struct ReportOptions {
  std::vector<std::string> runs;
  std::string calibration_run;
  std::vector<double> alphas{0.05, 0.1, 0.2};
  std::string out;
  std::string db;
  std::string run_id;  // default: the output directory's basename
  bool replace = false;
  int bootstrap = 2000;
  std::string fusion = "fisher";
  int window = 0;              // 0: the runs' own T_w
  int consistency_window = 0;  // likewise
};

std::vector<eval::EpisodeOutcome> load_run(const std::string& dir) {
  const auto path = (fs::path(dir) / "episodes.jsonl").string();
  if (!fs::exists(path))
    throw UsageError(dir + ": no episodes.jsonl (not a qualm eval run directory)");
  return eval::read_outcomes(path);
}

void report(const ReportOptions& o) {
  std::vector<eval::EpisodeOutcome> episodes;
  for (const auto& r : o.runs) {
    for (auto& e : load_run(r)) episodes.push_back(std::move(e));
  }
  if (episodes.empty()) throw UsageError("no episodes in the given runs");
  eval::ReportConfig rc;
  rc.K = episodes.front().K;
  rc.sigma = episodes.front().sigma;
  rc.bootstrap = o.bootstrap;
  rc.fusion = uq::parse_fusion_rule(o.fusion);
  std::vector<eval::EpisodeOutcome> calibration;
  if (!o.calibration_run.empty()) calibration = load_run(o.calibration_run);
  try {
    if (o.window > 0 || o.consistency_window > 0) {
      const int window = o.window > 0 ? o.window : episodes.front().window;
      eval::rewindow(episodes, window, o.consistency_window);
      eval::rewindow(calibration, window, o.consistency_window);
    }
  } catch (const std::invalid_argument& e) {
    throw UsageError(std::string("--window: ") + e.what());
  }
  std::vector<eval::ConformalRow> conformal;
  std::map<std::string, double> thresholds;
  if (!calibration.empty()) {
    // The fused detector's references are the calibration run's successes that `qualm
    // eval calibrate` writes for the service (Fisher: the even seeds); the conformal
    // table splits them further to keep a held-out half.
    std::vector<eval::EpisodeOutcome> both = calibration;
    both.insert(both.end(), episodes.begin(), episodes.end());
    try {
      const auto members = eval::fusion_members(both);
      const auto take = eval::deployed_references(rc.fusion);
      eval::add_fused(episodes, eval::make_fusion(calibration, members, rc.fusion, take));
      eval::add_fused_at_other_settings(episodes, calibration, members, rc.fusion, take);
    } catch (const std::invalid_argument& e) {
      std::fprintf(stderr, "qualm eval: warning: no fused detector: %s\n", e.what());
    }
    conformal = eval::conformal(calibration, episodes, o.alphas, rc.fusion);
    for (const auto& r : conformal) {
      if (std::abs(r.alpha - 0.1) < 1e-9) thresholds[r.method] = r.threshold.delta;
    }
  }
  print_report(episodes, rc, conformal);
  const auto results = eval::results_json(episodes, rc, conformal);
  const std::string out = o.out.empty() ? o.runs.front() : o.out;
  fs::create_directories(out);
  std::ofstream(fs::path(out) / "results.json") << results.dump(2) << "\n";
  eval::write_csv((fs::path(out) / "episodes.csv").string(), episodes, thresholds);
  std::fprintf(stderr, "qualm eval: wrote %s/results.json and %s/episodes.csv\n", out.c_str(),
               out.c_str());
  if (!o.db.empty()) {
    nlohmann::json config = {{"runs", o.runs},
                             {"calibration_run", o.calibration_run},
                             {"alphas", o.alphas},
                             {"fusion", o.fusion}};
    if (o.window > 0) config["window"] = o.window;
    if (o.consistency_window > 0) config["consistency_window"] = o.consistency_window;
    store_in_db(o.db, o.run_id.empty() ? fs::path(out).filename().string() : o.run_id, config,
                results, episodes, o.replace);
  }
}

struct CalibrateOptions {
  std::string run;
  std::vector<double> alphas{0.05, 0.1, 0.2};
  std::string out = "calibration.json";
  std::string model_id;
  std::string fusion = "fisher";
};

void calibrate(const CalibrateOptions& o) {
  const auto episodes = load_run(o.run);
  std::ifstream in(fs::path(o.run) / "run.json");
  const auto config = nlohmann::json::parse(in);
  if (config.value("seeds", "") != "calibration") {
    std::fprintf(stderr,
                 "qualm eval: warning: %s was not run with --seeds calibration; its seeds may "
                 "overlap the test episodes\n",
                 o.run.c_str());
  }
  const std::vector<double>& alphas = o.alphas;
  const std::string model_id =
      o.model_id.empty() ? fs::path(config.value("model", "")).stem().string() : o.model_id;
  const auto c = eval::make_calibration(episodes, alphas, config.value("window", 5), model_id,
                                        uq::parse_fusion_rule(o.fusion));
  if (c.thresholds.empty()) throw UsageError(o.run + ": no successful episodes to calibrate on");
  for (const auto& t : c.thresholds) {
    std::printf("%-13s K=%d sigma=%g alpha %.2f  delta %.6g  (N = %d successes)%s\n",
                t.method.c_str(), t.samples, t.sigma, t.alpha, t.delta, t.n,
                std::isfinite(t.delta) ? "" : "  +inf: too few successes for this alpha");
  }
  uq::save_calibration(c, o.out);
  std::fprintf(stderr, "qualm eval: wrote %s (model %s)\n", o.out.c_str(), c.model_id.c_str());
}

void add_eval(CLI::App& verb) {
  verb.require_subcommand(1);
  auto ro = std::make_shared<RunOptions>();
  auto* r =
      verb.add_subcommand("run", "Roll a model out on suites; every detector on the same rollouts");
  r->add_option("--model", ro->model_path, "weights file")->capture_default_str();
  r->add_option("--suites", ro->suites, "comma-separated suites, e.g. goal-pos,goal-env,long")
      ->delimiter(',')
      ->capture_default_str();
  r->add_option("--episodes", ro->episodes, "episodes per suite (tasks and seeds spread evenly)")
      ->capture_default_str()
      ->check(CLI::Range(1, 100000));
  r->add_flag("--quick", ro->quick, "at most 30 episodes per suite, for a fast look");
  r->add_option("--K", ro->K,
                "K_max: perturbed and sampled chunks per query (scores for every K <= K_max)")
      ->capture_default_str()
      ->check(CLI::Range(1, 64));
  r->add_option("--sigma", ro->sigma, "main perturbation scale")->capture_default_str();
  r->add_option("--sigmas", ro->extra_sigmas,
                "extra scales scored on the same rollouts, e.g. 0.05,0.1,0.5,1.0")
      ->delimiter(',')
      ->check(CLI::PositiveNumber);
  r->add_option("--head", ro->head, "flow | l1 (default: flow when the model has it)");
  r->add_option("--site-begin", ro->site_begin, "first perturbed backbone layer")
      ->capture_default_str();
  r->add_option("--site-end", ro->site_end, "one past the last perturbed layer (-1: all)")
      ->capture_default_str();
  r->add_option("--open-loop", ro->open_loop, "actions executed per query")->capture_default_str();
  r->add_option("--consistency-window", ro->consistency_window,
                "T_w of the consistency detector (perturbation and sampling keep the paper's 5)")
      ->capture_default_str()
      ->check(CLI::Range(1, 1000));
  r->add_option("--start-noise", ro->start_noise,
                "flow head: std of the executed chunk's start noise (1: as trained, 0: "
                "deterministic)")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 4.0));
  r->add_option("--sampled-start-noise", ro->sampled_start_noise,
                "flow head: std of the sampled chunks' start noises (1: the flow as trained; "
                "the --start-noise value: the spread the robot acts from). The rollouts do not "
                "depend on it, so two runs that differ only here score the same episodes")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 4.0));
  r->add_option("--threads", ro->threads, "episodes in parallel")
      ->capture_default_str()
      ->check(CLI::Range(1, 64));
  r->add_option("--seeds", ro->seeds, "test | calibration: disjoint seed ranges")
      ->capture_default_str();
  r->add_option("--out", ro->out, "run directory (resumes if it exists)")->required();
  // `--db` alone stores in the default database, `--db FILE` in FILE.
  auto* run_db = r->add_option("--db", ro->db,
                               "also store the run in this episode database (without a value: "
                               "$QUALM_DB, else data/qualm.db)")
                     ->expected(0, 1);
  r->add_option("--run-id", ro->run_id, "the run's id in the database (default: --out's name)");
  r->add_flag("--replace", ro->replace,
              "replace a stored run of the same id made with other settings (default: refuse)");
  r->add_flag("-q,--quiet", ro->quiet, "no progress lines");
  r->add_option("--scenes", ro->scenes,
                "scene directory (default: " + sim::default_scene_directory() + ")");
  r->add_option("--shard", ro->shard,
                "I/N: run only the episodes whose index in the run is I modulo N (0-based I), "
                "one machine's part; join the N run directories with eval merge")
      ->type_name("I/N");
  r->callback([ro, run_db] {
    if (run_db->count() > 0 && ro->db.empty()) ro->db = storage::default_database_path();
    run(*ro);
  });

  auto mo = std::make_shared<MergeOptions>();
  auto* m = verb.add_subcommand(
      "merge", "Join the run directories of a run's shards (eval run --shard) into one run");
  m->add_option("shards", mo->shards, "the shards' run directories, every shard once")
      ->required()
      ->check(CLI::ExistingDirectory);
  m->add_option("--out", mo->out,
                "the merged run directory: what one unsharded eval run would have written")
      ->required();
  m->add_option(
      "--scenes", mo->scenes,
      "the scene directory the shards ran with (default: " + sim::default_scene_directory() + ")");
  auto* merge_db = m->add_option("--db", mo->db,
                                 "also store the merged run in this episode database (without a "
                                 "value: $QUALM_DB, else data/qualm.db)")
                       ->expected(0, 1);
  m->add_option("--run-id", mo->run_id, "the run's id in the database (default: --out's name)");
  m->add_flag("--replace", mo->replace,
              "replace a stored run of the same id made with other settings (default: refuse)");
  m->add_flag("-q,--quiet", mo->quiet, "no progress lines");
  m->callback([mo, merge_db] {
    if (merge_db->count() > 0 && mo->db.empty()) mo->db = storage::default_database_path();
    merge(*mo);
  });

  auto po = std::make_shared<ReportOptions>();
  auto* p = verb.add_subcommand("report", "Tables, CSV and results.json from one or more runs");
  p->add_option("runs", po->runs, "run directories")->required()->check(CLI::ExistingDirectory);
  p->add_option("--calibration-run", po->calibration_run,
                "nominal run (calibration seeds) for conformal alerts")
      ->check(CLI::ExistingDirectory);
  p->add_option("--alphas", po->alphas, "target false-alarm rates")
      ->delimiter(',')
      ->capture_default_str()
      ->check(CLI::Range(0.0, 1.0));
  p->add_option("--out", po->out,
                "where results.json and episodes.csv go (default: the first run)");
  auto* report_db = p->add_option("--db", po->db,
                                  "also store the report in this episode database (without a "
                                  "value: $QUALM_DB, else data/qualm.db)")
                        ->expected(0, 1);
  p->add_option("--run-id", po->run_id,
                "the report's id in the database (default: the output directory's name)");
  p->add_flag("--replace", po->replace,
              "replace a stored run of the same id made with other settings (default: refuse)");
  p->add_option("--bootstrap", po->bootstrap, "bootstrap resamples")->capture_default_str();
  p->add_option("--fusion", po->fusion,
                "how the fused detector combines the members' conformal p-values (needs "
                "--calibration-run): fisher (threshold split-conformal) or bonferroni "
                "(threshold -ln alpha, conservative)")
      ->check(CLI::IsMember({"bonferroni", "fisher"}))
      ->capture_default_str();
  p->add_option("--window", po->window,
                "re-window perturbation and sampling with this T_w from the per-query traces "
                "(default: the runs' own); drops the other K and sigma scores")
      ->check(CLI::Range(1, 1000));
  p->add_option("--consistency-window", po->consistency_window,
                "re-window consistency with this T_w from its per-query trace (default: the "
                "runs' own)")
      ->check(CLI::Range(1, 1000));
  p->callback([po, report_db] {
    if (report_db->count() > 0 && po->db.empty()) po->db = storage::default_database_path();
    report(*po);
  });

  auto co = std::make_shared<CalibrateOptions>();
  auto* c = verb.add_subcommand("calibrate",
                                "Write alert thresholds (split conformal) from a nominal run");
  c->add_option("--run", co->run, "nominal run directory (use --seeds calibration)")
      ->required()
      ->check(CLI::ExistingDirectory);
  c->add_option("--alphas", co->alphas, "target false-alarm rates")
      ->delimiter(',')
      ->capture_default_str()
      ->check(CLI::Range(0.0, 1.0));
  c->add_option("--out", co->out, "calibration file for qualm-uncertainty --calibration")
      ->capture_default_str();
  c->add_option("--model-id", co->model_id,
                "model id the thresholds apply to (default: the run's model file stem)");
  c->add_option("--fusion", co->fusion,
                "the fused detector's rule: fisher (references from the even seeds, threshold "
                "split-conformal on the odd ones) or bonferroni (threshold -ln alpha)")
      ->check(CLI::IsMember({"bonferroni", "fisher"}))
      ->capture_default_str();
  c->callback([co] { calibrate(*co); });
}

VerbRegistrar registrar{
    "eval",
    "Evaluate failure detection: run rollouts (or shards of them), merge shards, report tables, "
    "calibrate thresholds",
    add_eval};

}  // namespace
}  // namespace qualm::tools
