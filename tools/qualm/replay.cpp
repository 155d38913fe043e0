// `qualm replay`: replay testing of recorded episodes, like `ros2 bag play` for policies.
// Three modes, one report:
//
//   open loop over DDS (default)  publish the recorded observations as a replay robot;
//                                 running qualm-policy / qualm-uncertainty answer them
//   --offline                     re-score in this process with --model (no DDS)
//   --resim                       re-run each episode's (suite, task, seed) in closed loop
//
// The compare report (always offline / resim, with --compare over DDS) goes to stdout as
// a table, to --report FILE as JSON and into the database's replay_reports table.
// Progress and warnings go to stderr. Library: replay/ (qualm::replay).
#include "model/build_info.hpp"
#include "model/layers.hpp"
#include "replay/compare.hpp"
#include "replay/dds_replay.hpp"
#include "replay/gate.hpp"
#include "replay/recording.hpp"
#include "replay/rescore.hpp"
#include "services/common/dispatcher.hpp"
#include "storage/database.hpp"
#include "tools/qualm/episode_filter.hpp"
#include "tools/qualm/verbs.hpp"
#include "uq/calibration.hpp"

#include <spdlog/spdlog.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <deque>
#include <filesystem>
#include <fstream>
#include <functional>
#include <iostream>
#include <set>

namespace qualm::tools {
namespace {

namespace fs = std::filesystem;
using clock = std::chrono::steady_clock;

struct ReplayOptions {
  std::string db;
  EpisodeFilterFlags filter;
  std::vector<std::string> episode_ids;
  bool include_running = false;

  bool offline = false, resim = false, compare = false;
  // DDS
  std::optional<int> domain;
  std::string qos_file;
  std::string security_dir;  // empty: $QUALM_SECURITY, else no security
  double rate_hz = 0;
  double timeout_s = 5;
  double discovery_s = 10;
  int loops = 1;
  int start_offset = 0;
  std::string robot_id;
  // model (offline / resim)
  std::string model_path, model_id, head;
  std::optional<int> K;
  std::optional<float> sigma;
  int site_begin = 0, site_end = -1;
  bool no_sampling = false;
  int threads = 1;
  int open_loop = 4;
  float start_noise = model::kDeployedStartNoise;
  std::string scenes;
  // scoring
  std::string calibration;
  std::optional<double> threshold_perturbation, threshold_sampling;
  std::string alert_method = "fused";  // whose alerts the report compares
  double alpha = 0.1;
  int window = 5;
  double early_fraction = 0.7;
  // report
  std::string report_path, report_id, label;
  std::vector<std::string> gates;  // --gate, each a comma-separated list
  std::string junit_path;
  bool no_store = false;
  bool strict = false;
  bool quiet = false;  // no line per replayed episode
};

std::string mode_of(const ReplayOptions& o) {
  return o.offline ? "offline" : o.resim ? "resim" : "open-loop";
}

std::string fmt_score(double v) {
  if (!std::isfinite(v)) return "-";
  char buf[32];
  std::snprintf(buf, sizeof buf, "%.5f", v);
  return buf;
}

// The query settings of a re-scoring: flags win, else what the episode was recorded with.
model::QueryConfig query_for(const ReplayOptions& o, const model::Weights& weights,
                             const replay::RecordedEpisode& rec) {
  model::QueryConfig q;
  std::string head = o.head;
  if (head.empty()) head = rec.head.empty() ? (weights.config.flow_head ? "flow" : "l1") : rec.head;
  q.head = model::parse_head(head);
  q.K = o.K.value_or(rec.K > 0 ? rec.K : 5);
  q.sigma = o.sigma.value_or(rec.K > 0 ? float(rec.sigma) : 0.25f);
  q.site_begin = o.site_begin;
  q.site_end = o.site_end;
  q.start_noise_scale = o.start_noise;  // not recorded: qualm-policy's default unless given
  // The sampled chunks draw from the same random stream: sampling on or off must match
  // the recording for its scores to be reproduced.
  q.sampling = q.head == model::Head::flow && !o.no_sampling && (rec.sampling || rec.head.empty());
  return q;
}

uncertainty::TrackerConfig tracker_config(const ReplayOptions& o) {
  uncertainty::TrackerConfig t;
  t.window = o.window;
  t.early_fraction = o.early_fraction;
  t.alpha = o.alpha;
  t.perturbation_threshold = o.threshold_perturbation;
  t.sampling_threshold = o.threshold_sampling;
  if (!o.calibration.empty()) {
    try {
      t.calibration = uq::load_calibration(o.calibration);
    } catch (const std::exception& e) {
      throw UsageError(e.what());
    }
  }
  return t;
}

// The candidate model's own thresholds, beside its weights as qualm demo expects them
// (models/flow-kp3.qvla -> models/flow-kp3.calibration.json): used when the recorded
// thresholds were made for other settings, and for the fused detector's references
// (replay/rescore.hpp, ThresholdChoice).
std::optional<uq::Calibration> model_calibration(const ReplayOptions& o, std::string& file) {
  if (o.model_path.empty() || !o.calibration.empty()) return {};
  file = (fs::path(o.model_path).parent_path() / fs::path(o.model_path).stem()).string() +
         ".calibration.json";
  if (!fs::exists(file)) return {};
  try {
    return uq::load_calibration(file);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "qualm replay: ignoring %s: %s\n", file.c_str(), e.what());
    return {};
  }
}

std::string joined_gates(const ReplayOptions& o) {
  std::string all;
  for (const auto& g : o.gates) all += (all.empty() ? "" : ",") + g;
  return all;
}

nlohmann::json config_json(const ReplayOptions& o) {
  nlohmann::json j = {{"mode", mode_of(o)},
                      {"start_offset", o.start_offset},
                      {"window", o.window},
                      {"early_fraction", o.early_fraction},
                      {"alert_method", o.alert_method}};
  if (!o.model_path.empty()) j["model"] = o.model_path;
  if (o.K) j["K"] = *o.K;
  if (o.sigma) j["sigma"] = *o.sigma;
  if (!o.head.empty()) j["head"] = o.head;
  if (o.site_begin != 0 || o.site_end != -1) {
    j["site_begin"] = o.site_begin;
    j["site_end"] = o.site_end;
  }
  if (!o.offline && !o.resim) {
    j["rate_hz"] = o.rate_hz;
    j["loops"] = o.loops;
  }
  if (o.resim) j["open_loop"] = o.open_loop;
  if (o.offline || o.resim) j["start_noise"] = o.start_noise;
  if (!o.calibration.empty()) j["calibration"] = o.calibration;
  if (!o.gates.empty()) j["gate"] = joined_gates(o);
  return j;
}

void run_replay(ReplayOptions& o) {
  if (o.offline && o.resim) throw UsageError("--offline and --resim are different modes: pick one");
  if ((o.offline || o.resim) && o.model_path.empty()) {
    throw UsageError(std::string("--") + (o.offline ? "offline" : "resim") +
                     " needs --model FILE (the weights to re-score with)");
  }
  if (!o.offline && !o.resim && !o.model_path.empty()) {
    throw UsageError(
        "--model is for --offline / --resim; over DDS the running qualm-policy "
        "decides the model");
  }
  if (o.resim && o.start_offset > 0) {
    throw UsageError("--start-offset does not apply to --resim (a re-simulation starts at step 0)");
  }
  const bool report = o.compare || o.offline || o.resim;
  // Gates are checked before anything runs: a typo must not cost a replay.
  std::vector<replay::Gate> gates;
  if (!o.gates.empty()) {
    if (!report) throw UsageError("--gate needs a report: add --compare (or --offline / --resim)");
    try {
      gates = replay::parse_gates(joined_gates(o));
      replay::check_gates_for_mode(gates, mode_of(o));
    } catch (const std::invalid_argument& e) {
      throw UsageError(std::string("--gate: ") + e.what());
    }
  } else if (!o.junit_path.empty()) {
    throw UsageError("--junit writes the gates' results: it needs --gate");
  }

  // Signals first, before any thread exists (DDS, OpenMP), so every thread inherits the mask.
  std::optional<dds::StopOnSignals> signals;
  if (!o.offline && !o.resim) signals.emplace();

  // The model first, for the in-process modes: a bad file fails before any decoding.
  model::Weights weights;
  std::optional<sim::SceneLibrary> library;
  if (o.offline || o.resim) {
    model::set_threads(o.threads);
    try {
      weights = model::Weights::load(o.model_path);
    } catch (const std::exception& e) {
      throw UsageError("--model: " + std::string(e.what()));
    }
    if (o.model_id.empty()) o.model_id = fs::path(o.model_path).stem().string();
    if (o.resim) {
      try {
        library.emplace(o.scenes.empty() ? sim::default_scene_directory() : o.scenes);
      } catch (const std::exception& e) {
        throw UsageError("--scenes: " + std::string(e.what()));
      }
    }
  }

  // Selection and recordings (read-only).
  if (!fs::exists(o.db)) throw UsageError(o.db + ": no such database (--db or $QUALM_DB)");
  auto opened = storage::EpisodeReader::open(o.db);
  if (!opened.ok()) throw UsageError(opened.status().message());
  auto reader = std::move(opened).value();
  replay::Selection selection;
  selection.filter = o.filter.resolved();
  check_filter_names(*reader, selection.filter, o.db);
  selection.episode_ids = o.episode_ids;
  selection.include_running = o.include_running;
  auto rows = replay::select_episodes(*reader, selection);
  if (!rows.ok()) throw UsageError(rows.status().message());
  std::fprintf(stderr, "qualm replay: %zu episode%s from %s (%s)\n", rows.value().size(),
               rows.value().size() == 1 ? "" : "s", o.db.c_str(), mode_of(o).c_str());

  // Said once per recorded build: on another instruction set or thread count the floats
  // round differently, so "exact" is not the claim any more (replay/compare.hpp).
  std::set<std::string> warned_builds;
  const std::string here = model::build_isa();
  auto warn_if_other_build = [&](const replay::RecordedEpisode& ep) {
    const std::string key = ep.build_isa + "|" + std::to_string(ep.model_threads);
    if (!warned_builds.insert(key).second) return;
    if (ep.build_isa.empty()) {
      std::fprintf(stderr,
                   "qualm replay: episode '%s' does not record its policy's build (recorded "
                   "before builds were stored): scores are compared as if on this build (%s)\n",
                   ep.row.episode_id.c_str(), here.c_str());
    } else if (replay::simd_of(ep.build_isa) != replay::simd_of(here) ||
               ep.model_threads != model::threads()) {
      std::fprintf(stderr,
                   "qualm replay: episode '%s' was recorded on %s (%s, %d model thread%s); this "
                   "build is %s with %d: floats round differently, so scores are compared within "
                   "a relative tolerance of %g instead of exactly\n",
                   ep.row.episode_id.c_str(), ep.build_isa.c_str(), ep.cpu_model.c_str(),
                   ep.model_threads, ep.model_threads == 1 ? "" : "s", here.c_str(),
                   model::threads(), replay::kCrossIsaScoreTolerance);
    }
  };

  // Episodes are loaded one at a time (decoded frames are large) and their frames freed
  // once replayed; the deque keeps the rest for the report at stable addresses.
  std::deque<replay::RecordedEpisode> recorded;
  auto load = [&](const storage::EpisodeRow& row) -> const replay::RecordedEpisode* {
    auto ep = replay::load_episode(*reader, row, /*with_frames=*/!o.resim);
    if (!ep.ok()) {
      if (o.strict) throw UsageError(ep.status().message() + "; stopped (--strict)");
      std::fprintf(stderr, "qualm replay: skipping: %s\n", ep.status().message().c_str());
      return nullptr;
    }
    if (!o.resim) {
      const auto missing = ep.value().steps_without_frames();
      if (!missing.empty()) {
        const std::string msg = "episode '" + row.episode_id + "' has no frames at step " +
                                std::to_string(missing.front()) + " (" +
                                std::to_string(missing.size()) + " of " +
                                std::to_string(ep.value().queries.size()) +
                                " query steps; recorded with qualm-storage --frame-every > 1?)";
        if (o.strict) throw UsageError(msg + "; stopped (--strict)");
        std::fprintf(stderr, "qualm replay: skipping: %s\n", msg.c_str());
        return nullptr;
      }
    }
    if (o.offline) warn_if_other_build(ep.value());
    recorded.push_back(std::move(ep).value());
    return &recorded.back();
  };
  auto free_frames = [](replay::RecordedEpisode& rec) {
    for (auto& q : rec.queries) {
      std::vector<std::uint8_t>().swap(q.agentview);
      std::vector<std::uint8_t>().swap(q.wrist);
    }
  };

  const auto tracker = tracker_config(o);
  std::string own_calibration_file;
  const auto own_calibration = model_calibration(o, own_calibration_file);
  replay::ThresholdChoice choice;
  choice.flag = {tracker.perturbation_threshold, tracker.sampling_threshold};
  if (tracker.calibration) choice.calibration = &*tracker.calibration;
  choice.calibration_file = o.calibration;
  if (own_calibration) choice.model_calibration = &*own_calibration;
  choice.model_calibration_file = own_calibration_file;
  choice.alpha = o.alpha;
  choice.window = o.window;
  {
    // As the service: --calibration's, else the candidate model's own, else 1.
    uncertainty::TrackerConfig window_source = tracker;
    if (!window_source.calibration && own_calibration) window_source.calibration = *own_calibration;
    choice.consistency_window = uncertainty::consistency_window(window_source);
  }
  // One replay of one recorded episode, by mode.
  auto in_process = [&](const replay::RecordedEpisode& rec, int) {
    if (o.offline) {
      replay::OfflineConfig oc;
      oc.model_id = o.model_id;
      oc.query = query_for(o, weights, rec);
      oc.tracker = tracker;
      oc.calibration_file = o.calibration;
      oc.model_calibration = choice.model_calibration;
      oc.model_calibration_file = own_calibration_file;
      oc.start_offset = o.start_offset;
      return replay::rescore_offline(weights, rec, oc);
    }
    const auto q = query_for(o, weights, rec);
    replay::ResimConfig rc;
    rc.model_id = o.model_id;
    rc.rollout.head = q.head;
    rc.rollout.K = q.K;
    rc.rollout.sigma = q.sigma;
    rc.rollout.site_begin = q.site_begin;
    rc.rollout.site_end = q.site_end;
    rc.rollout.open_loop = o.open_loop;
    rc.rollout.start_noise_scale = q.start_noise_scale;
    rc.rollout.window = o.window;
    rc.rollout.consistency_window = choice.consistency_window;
    rc.rollout.early_fraction = o.early_fraction;
    rc.rollout.image_size = weights.config.image_size;
    rc.thresholds = choice;
    return replay::resimulate(weights, *library, rec, rc);
  };
  const auto stopped = [&] { return signals && signals->received() != 0; };
  // What the candidate's thresholds say about comparing alerts, once per distinct sentence
  // (replay/rescore.hpp, ThresholdChoice): the compared alert method's, and why fused fell
  // back to perturbation.
  std::set<std::string> said;
  auto warn_thresholds = [&](const replay::RecordedEpisode& rec,
                             const replay::CandidateEpisode& cand) {
    auto say = [&](const std::string& note) {
      if (!note.empty() && said.insert(note).second) {
        std::fprintf(stderr, "qualm replay: alerts: %s (first: episode '%s')\n", note.c_str(),
                     rec.row.episode_id.c_str());
      }
    };
    const int m = replay::compared_alert_method(rec, cand, o.alert_method);
    if (o.alert_method == "fused" && m != replay::kFused) {
      say("fused alerts compared as perturbation: " +
          replay::alerts_not_comparable(rec, cand, replay::kFused));
    }
    std::string note = cand.threshold[m].note;
    if (note.empty()) note = replay::alerts_not_comparable(rec, cand, m);
    say(note);
  };
  auto run_all = [&](const std::function<replay::CandidateEpisode(const replay::RecordedEpisode&,
                                                                  int)>& replay_one) {
    std::vector<replay::EpisodeComparison> out;
    const int loops = (o.offline || o.resim) ? 1 : o.loops;
    const int total = int(rows.value().size()) * loops;
    for (int loop = 0; loop < loops && !stopped(); ++loop) {
      for (const auto& row : rows.value()) {
        if (stopped()) break;
        const auto t0 = clock::now();
        const replay::RecordedEpisode* loaded = load(row);
        if (!loaded) continue;
        const replay::RecordedEpisode& rec = *loaded;
        replay::EpisodeComparison c;
        c.recorded = &rec;
        try {
          c.candidate = replay_one(rec, loop);
        } catch (const std::invalid_argument& e) {
          throw UsageError("episode '" + rec.row.episode_id + "': " + e.what());
        }
        warn_thresholds(rec, c.candidate);
        c.baseline = replay::baseline_scores(rec, o.start_offset, o.window, o.early_fraction);
        c.deviation = replay::action_deviation(rec, c.candidate);
        const double s = std::chrono::duration<double>(clock::now() - t0).count();
        std::string outcome;
        if (c.candidate.outcome) outcome = ", " + rec.row.outcome + " -> " + *c.candidate.outcome;
        if (!o.quiet) {
          std::fprintf(
              stderr, "qualm replay: [%zu/%d] %s -> %s: %zu queries, score %s -> %s%s (%.1f s)\n",
              out.size() + 1, total, rec.row.episode_id.c_str(), c.candidate.episode_id.c_str(),
              c.candidate.queries.size(), fmt_score(c.baseline.score[0]).c_str(),
              fmt_score(c.candidate.score[0]).c_str(), outcome.c_str(), s);
          for (const auto& note : c.candidate.notes)
            std::fprintf(stderr, "qualm replay:     note: %s\n", note.c_str());
        }
        out.push_back(std::move(c));
        free_frames(recorded.back());
      }
    }
    if (out.empty() && !stopped()) {
      throw UsageError("none of the " + std::to_string(rows.value().size()) +
                       " selected episodes could be replayed (see above)");
    }
    return out;
  };

  std::vector<replay::EpisodeComparison> comparisons;
  if (o.offline || o.resim) {
    comparisons = run_all(in_process);
  } else {
    dds::ParticipantOptions po;
    po.domain_id = dds::resolve_domain_id(o.domain);
    po.qos_file = o.qos_file;
    po.name = "qualm-replay";
    po.security_dir = dds::resolve_security_dir(o.security_dir);
    po.identity = "replay";
    dds::Participant participant(po);
    replay::DdsReplayConfig rc;
    rc.rate_hz = o.rate_hz;
    rc.answer_timeout = std::chrono::milliseconds(std::int64_t(o.timeout_s * 1000));
    rc.settle_timeout = rc.answer_timeout;
    rc.discovery_timeout = std::chrono::milliseconds(std::int64_t(o.discovery_s * 1000));
    rc.start_offset = o.start_offset;
    rc.robot_id = o.robot_id;
    rc.collect_scores = o.compare;
    rc.early_fraction = o.early_fraction;
    replay::Replayer replayer(participant, rc);
    auto stopping = signals->stop_with([&] { replayer.stop(); });
    std::fprintf(stderr, "qualm replay: waiting for qualm-policy%s on domain %d ...\n",
                 o.compare ? " and qualm-uncertainty" : "", po.domain_id);
    replayer.wait_for_services();
    comparisons = run_all(
        [&](const replay::RecordedEpisode& rec, int loop) { return replayer.replay(rec, loop); });
  }
  const int done = int(comparisons.size());
  if (signals && signals->received()) std::fprintf(stderr, "qualm replay: stopped by a signal\n");
  if (!report) {
    std::fprintf(stderr, "qualm replay: %d episode%s published (--compare for a report)\n", done,
                 done == 1 ? "" : "s");
    return;
  }
  if (comparisons.empty()) {
    if (stopped()) return;  // stopped before the first episode: nothing to report
    throw std::runtime_error("nothing was replayed, so there is no report");
  }

  replay::ReportHeader header;
  header.database = fs::path(o.db).filename().string();
  header.filter = replay::filter_json(selection);
  header.mode = mode_of(o);
  header.alert_method = o.alert_method;
  const auto& first = comparisons.front();
  header.baseline = {"recorded", first.recorded->model_id, first.recorded->head, first.recorded->K,
                     first.recorded->sigma};
  const auto& cand = first.candidate;
  std::string label = o.label;
  if (label.empty()) {
    char buf[96];
    std::snprintf(buf, sizeof buf, "%s K=%d sigma=%g", mode_of(o).c_str(), cand.K, cand.sigma);
    label = buf;
  }
  header.candidate = {label, cand.model_id, cand.head, cand.K, cand.sigma};
  if (o.offline || o.resim) {
    header.replay_build = {model::build_isa(), model::cpu_model(), model::threads()};
  }
  auto json = replay::report_json(header, comparisons);
  std::vector<replay::GateResult> gate_results;
  if (!gates.empty()) {
    gate_results = replay::evaluate_gates(gates, json);
    json["gate"] = replay::gates_json(joined_gates(o), gate_results);
  }
  std::cout << replay::report_table(json);
  std::cout.flush();
  for (const auto& r : gate_results) {
    std::fprintf(stderr, "qualm replay: gate %-28s %s\n", r.gate.text.c_str(), r.message.c_str());
  }
  if (!o.junit_path.empty()) {
    std::ofstream out(o.junit_path);
    if (!(out << replay::junit_xml(gate_results))) throw UsageError("cannot write " + o.junit_path);
    std::fprintf(stderr, "qualm replay: wrote %s\n", o.junit_path.c_str());
  }
  if (!o.report_path.empty()) {
    std::ofstream out(o.report_path);
    if (!(out << json.dump(2) << "\n")) throw UsageError("cannot write " + o.report_path);
    std::fprintf(stderr, "qualm replay: wrote %s\n", o.report_path.c_str());
  }
  if (!o.no_store) {
    const std::string id =
        o.report_id.empty() ? "replay-" + std::to_string(dds::now_ns() / 1000000) : o.report_id;
    if (auto s = replay::store_report(o.db, id, config_json(o), json); !s.ok()) {
      throw std::runtime_error(s.message());
    }
    std::fprintf(stderr, "qualm replay: stored report '%s' in %s (dashboard: Evaluation page)\n",
                 id.c_str(), o.db.c_str());
  }
  if (!gates.empty()) {
    int failed = 0;
    for (const auto& r : gate_results) failed += !r.passed;
    if (failed > 0) {
      throw ExitWith(base::kExitCheckFailed, "replay gate failed: " + std::to_string(failed) +
                                                 " of " + std::to_string(gate_results.size()) +
                                                 " gates (exit " +
                                                 std::to_string(base::kExitCheckFailed) + ")");
    }
    std::fprintf(stderr, "qualm replay: gate passed (%zu gates)\n", gate_results.size());
  }
}

void add_replay(CLI::App& verb) {
  auto o = std::make_shared<ReplayOptions>();
  o->db = storage::default_database_path();
  verb.footer(
      "Modes:\n"
      "  (default)   open loop over DDS: each selected episode is published as robot\n"
      "              replay-<robot> (EpisodeEvent start, one Observation per recorded query\n"
      "              step, EpisodeEvent end with the recorded outcome); qualm-policy (and, for\n"
      "              --compare, qualm-uncertainty) must run on --domain.\n"
      "  --offline   re-score in this process with --model, as qualm-policy and\n"
      "              qualm-uncertainty would (noise from the episode's seed): the recording's\n"
      "              model and settings reproduce its stored scores exactly.\n"
      "  --resim     re-run each episode's (suite, task, seed) in the simulator with --model;\n"
      "              the report adds the new outcome.\n"
      "K, sigma and head default to what each episode was recorded with. The start noise\n"
      "is not recorded and defaults to qualm-policy's 0.5; recordings made before\n"
      "qualm-policy had --start-noise ran at 1.\n\n"
      "Examples:\n"
      "  qualm replay --outcome failure --offline \\\n"
      "      --model models/flow-kp3.qvla --K 2\n"
      "  qualm replay --suite goal-env --compare --rate 0 --report r.json\n"
      "  qualm replay --episode robot-1-1765-3 --resim --model new.qvla\n"
      "  qualm replay --offline --model models/flow-kp3.qvla \\\n"
      "      --gate 'auc>=-0.01,alerts_lost<=2' --junit gate.xml\n"
      "Exit status: 0 ok (every gate passed), 1 error, 2 usage error (also an unknown or\n"
      "malformed gate, or one this mode cannot measure), 3 a gate failed.\n"
      "Report shape: docs/api.md (replay_reports.report); guide: docs/replay.md");

  verb.add_option("--db", o->db, "episode database (default: $QUALM_DB, else data/qualm.db)")
      ->capture_default_str();
  // --model is the weights file here; the recorded model id filters as --recorded-model.
  add_episode_filter_flags(verb, o->filter, "--recorded-model");
  verb.add_option("--episode", o->episode_ids, "episode id (repeatable; overrides the filters)");
  verb.add_flag("--include-running", o->include_running,
                "also select episodes that never ended (default: ended ones only)");
  verb.add_flag("--strict", o->strict,
                "fail when a selected episode cannot be replayed (default: skip it, say why)");

  auto* modes = verb.add_option_group("mode");
  modes->add_flag("--offline", o->offline, "re-score without DDS (needs --model)");
  modes->add_flag("--resim", o->resim, "closed-loop re-simulation (needs --model)");
  verb.add_flag("--compare", o->compare,
                "over DDS: collect PolicyOutput, Uncertainty and FailureAlert and write the "
                "report (always on offline / resim)");

  verb.add_option("--domain", o->domain, "DDS domain id (default: $QUALM_DOMAIN, else 0)");
  verb.add_option("--qos-file", o->qos_file,
                  "QoS profile XML (default: " + dds::resolve_qos_file() + ")");
  verb.add_option("--security", o->security_dir,
                  "DDS Security: the directory scripts/make-certs made (default: $QUALM_SECURITY; "
                  "unset: no security)");
  verb.add_option("--rate", o->rate_hz,
                  "observations per second; 0 = lock-step: wait for each PolicyOutput")
      ->capture_default_str()
      ->check(CLI::NonNegativeNumber);
  verb.add_option("--timeout", o->timeout_s,
                  "seconds to wait for a PolicyOutput (lock-step) and for the last scores")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  verb.add_option("--discovery-timeout", o->discovery_s, "seconds to wait for the services")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  verb.add_option("--loop", o->loops, "replay the selection N times (DDS)")
      ->capture_default_str()
      ->check(CLI::Range(1, 100000));
  verb.add_option("--start-offset", o->start_offset,
                  "skip the first N query steps (policy queries, not seconds) of each episode")
      ->capture_default_str()
      ->check(CLI::NonNegativeNumber);
  verb.add_option("--robot-id", o->robot_id,
                  "publish as this robot (default: replay-<recorded robot id>)");

  verb.add_option("--model", o->model_path, "weights file (--offline, --resim)")
      ->check(CLI::ExistingFile);
  verb.add_option("--model-id", o->model_id, "model id in the report (default: the file's stem)");
  verb.add_option("--head", o->head, "flow | l1 (default: as recorded)")
      ->check(CLI::IsMember({"flow", "l1"}));
  verb.add_option("--K", o->K, "perturbed chunks per query (default: as recorded)")
      ->check(CLI::Range(1, 64));
  verb.add_option("--sigma", o->sigma, "perturbation noise std (default: as recorded)")
      ->check(CLI::NonNegativeNumber);
  verb.add_option("--site-begin", o->site_begin, "first perturbed backbone layer")
      ->capture_default_str();
  verb.add_option("--site-end", o->site_end, "one past the last perturbed layer (-1: last)")
      ->capture_default_str();
  verb.add_flag("--no-sampling", o->no_sampling, "skip the sampled chunks (flow head)");
  verb.add_option("--start-noise", o->start_noise,
                  "flow head: std of the executed chunk's start noise (default: qualm-policy's)")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 4.0));
  verb.add_option("--threads", o->threads,
                  "model threads (qualm-policy's default is 1; results depend on it)")
      ->capture_default_str()
      ->check(CLI::Range(1, 64));
  verb.add_option("--open-loop", o->open_loop, "actions executed per query (--resim)")
      ->capture_default_str()
      ->check(CLI::Range(1, 64));
  verb.add_option("--scenes", o->scenes,
                  "scene directory (--resim; default: " + sim::default_scene_directory() + ")");

  verb.add_option("--calibration", o->calibration,
                  "thresholds file for the candidate's alerts (default: the recorded thresholds)")
      ->check(CLI::ExistingFile);
  verb.add_option("--threshold-perturbation", o->threshold_perturbation,
                  "alert threshold delta on U_t (perturbation)");
  verb.add_option("--threshold-sampling", o->threshold_sampling,
                  "alert threshold delta on U_t (sampling)");
  verb.add_option("--alert-method", o->alert_method,
                  "whose alerts are compared, as qualm-uncertainty --alert-method: fused falls "
                  "back to perturbation for an episode where a side has no fused detector")
      ->capture_default_str()
      ->check(CLI::IsMember({"perturbation", "sampling", "consistency", "fused"}));
  verb.add_option("--alpha", o->alpha, "which calibrated threshold to use")->capture_default_str();
  verb.add_option("--window", o->window, "T_w (Eq. 6), as the uncertainty service")
      ->capture_default_str()
      ->check(CLI::Range(1, 1000));
  verb.add_option("--early-fraction", o->early_fraction, "early cut of the episode score")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 1.0));

  verb.add_option("--report", o->report_path, "also write the report as JSON to FILE");
  verb.add_option("--report-id", o->report_id, "replay_reports id (default: replay-<unix ms>)");
  verb.add_option("--label", o->label, "the candidate's name in the report");
  verb.add_flag("--no-store", o->no_store, "do not insert the report into the database");
  verb.add_flag("-q,--quiet", o->quiet, "no line per replayed episode (warnings and gates stay)");
  std::string metrics;
  for (const auto& m : replay::gate_metrics()) metrics += (metrics.empty() ? "" : ", ") + m.name;
  verb.add_option("--gate", o->gates,
                  "release gate on the report's changes, e.g. \"success>=-0.02,auc>=-0.01,"
                  "alerts_lost<=2\" (repeatable; exit 3 when one fails). Metrics: " +
                      metrics);
  verb.add_option("--junit", o->junit_path, "write the gates' results as JUnit XML to FILE");
  verb.callback([o] { run_replay(*o); });
}

VerbRegistrar registrar{
    "replay",
    "Replay recorded episodes (over DDS, offline or re-simulated) and compare old vs new scores",
    add_replay};

}  // namespace
}  // namespace qualm::tools
