// `qualm dataset`: expert demonstrations on nominal scenes with training instructions,
// written to a dataset file (docs/dataset.md). Resumable: demos already in the file are
// skipped, so rerunning the same command after an interruption completes it.
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <memory>
#include <mutex>
#include <random>
#include <string>
#include <vector>

#include "base/parallel.hpp"
#include "base/progress.hpp"
#include "demos/dataset.hpp"
#include "eval/rollout.hpp"
#include "eval/runner.hpp"
#include "model/vla.hpp"
#include "model/weights.hpp"
#include "sim/episode.hpp"
#include "sim/expert.hpp"
#include "sim/scene.hpp"
#include "tools/qualm/verbs.hpp"

namespace {

using namespace qualm::demos;  // Demo, DemoStep, DatasetWriter, read_dataset
using namespace qualm::sim;

struct DatasetOptions {
  std::string scenes;
  std::vector<std::string> suites{"spatial", "object", "goal", "long"};
  int episodes_per_task = 50;
  std::string out = "data/demos.qds";
  int size = 64;
  std::uint64_t first_seed = 0;
  // The expert's noise, pushes, detours and misses (its defaults); fine_noise follows
  // noise (noise * 0.3).
  ExpertConfig expert;
  std::string label = "clean";
  // DAgger: a learned policy drives part of each episode, the expert labels every state.
  std::string policy_model;
  float policy_share = 0.5f;  // fraction of query windows the policy drives
  int open_loop = 4;          // actions of the policy's chunk per query window
  // Takeover: a learned policy drives whole episodes, the expert takes over at seeded steps.
  std::string takeover_model;
  int takeovers_per_failure = 2;
  float takeover_success_share = 0.25f;
  int threads = 1;  // takeover rollouts in parallel
  bool check = false;
  bool quiet = false;
};

// A learned policy as qualm-robot runs it: the nominal chunk of `weights`, one query per
// window of `open_loop` steps (the caller says when a window starts).
class NominalPolicy {
 public:
  NominalPolicy(const qualm::model::Weights& weights, std::uint64_t seed)
      : weights_(weights), state_(weights, config(weights), seed) {}

  void query(Episode& ep) {
    const Observation& obs = ep.observation();
    const qualm::model::Observation in = qualm::eval::to_model(obs, weights_.config.image_size);
    qualm::model::query(weights_, state_, in, result_);
  }
  // Action `i` of the last query's chunk.
  Action action(int i) const {
    Action out{};
    for (int d = 0; d < result_.d && d < int(out.size()); ++d)
      out[d] = result_.nominal[std::size_t(i) * result_.d + d];
    return out;
  }

 private:
  static qualm::model::QueryConfig config(const qualm::model::Weights& w) {
    qualm::model::QueryConfig q;
    q.head = w.config.flow_head ? qualm::model::Head::flow : qualm::model::Head::l1;
    q.K = 1;
    q.sigma = 0.f;
    q.sampling = false;
    q.start_noise_scale = 1.0f;  // as trained, as the takeover rounds of docs/results.md ran
    return q;
  }
  const qualm::model::Weights& weights_;
  qualm::model::InferenceState state_;
  qualm::model::QueryResult result_;
};

// The learned policy of a DAgger episode. Per window, a seeded coin decides whether the
// policy or the (noisy) expert acts; the expert is asked every step either way, so its
// plan follows the world and its clean action labels every state.
class DaggerDriver {
 public:
  DaggerDriver(const qualm::model::Weights& weights, float share, int open_loop, std::uint64_t seed)
      : policy_(weights, seed), rng_(seed ^ 0xda66e5ull), share_(share), open_loop_(open_loop) {}

  // The action to execute at this step, given the expert's (noisy) action.
  Action act(Episode& ep, const Action& expert_action) {
    if (step_ % open_loop_ == 0) {
      policy_window_ = std::uniform_real_distribution<float>(0.f, 1.f)(rng_) < share_;
      if (policy_window_) policy_.query(ep);
    }
    const int a = step_++ % open_loop_;
    return policy_window_ ? policy_.action(a) : expert_action;
  }

 private:
  NominalPolicy policy_;
  std::mt19937_64 rng_;
  float share_;
  int open_loop_;
  int step_ = 0;
  bool policy_window_ = false;
};

// Records the episode from its current state to its end: the images and proprio seen, the
// expert's labels and waypoints. The (noisy) expert acts, or `dagger` in its windows.
Demo record_expert(Episode& ep, Expert& expert, const std::string& suite, int task,
                   std::uint64_t seed, const DatasetOptions& o, DaggerDriver* dagger = nullptr) {
  Demo demo;
  demo.suite = suite;
  demo.task = task;
  demo.seed = seed;
  demo.instruction = ep.instruction();
  demo.image_width = o.size;
  demo.image_height = o.size;
  demo.label = o.label;
  demo.has_waypoints = true;
  while (!ep.done()) {
    const Observation& obs = ep.observation();
    DemoStep st;
    st.agentview = obs.agentview.pixels;
    st.wrist = obs.wrist.pixels;
    st.proprio = obs.proprio;
    const Action noisy = expert.act(ep.world());
    const Action executed = dagger ? dagger->act(ep, noisy) : noisy;
    st.action = o.label == "clean" ? expert.last_clean_action() : executed;
    st.waypoint = expert.last_waypoint();
    ep.step(executed);
    demo.steps.push_back(std::move(st));
  }
  demo.success = ep.success();
  return demo;
}

ExpertConfig expert_config(const DatasetOptions& o) {
  ExpertConfig c = o.expert;
  c.fine_noise = o.expert.noise * 0.3f;
  return c;
}

// What one takeover rollout gave.
struct TakeoverResult {
  bool policy_success = false;
  int policy_length = 0;
  int takeovers = 0;       // expert takeovers tried
  std::vector<Demo> kept;  // those the expert finished (its labels proved to lead somewhere)
};

// Takeover (HG-DAgger with the scripted expert as the human): the policy drives the whole
// episode once; then, at seeded steps of that rollout (`takeovers_per_failure` if it
// failed, one with probability `takeover_success_share` if it succeeded), the episode is
// replayed with the policy's actions up to that step (same seed, same actions, same
// states, bit for bit) and the expert takes over from the state the policy left
// (Expert::take_over) and finishes the episode. The demo starts at the takeover: the
// first states are the policy's trouble (a lost knob, fingers shut beside the object,
// the wrong object held), the labels the expert's way out. Unlike --policy-model's mixed
// windows, every label is the expert's plan in states its own actions lead to.
TakeoverResult takeover_rollout(const qualm::model::Weights& weights, const Scene& scene,
                                const std::string& suite, int task, std::uint64_t seed,
                                const DatasetOptions& o) {
  TakeoverResult r;
  std::vector<Action> actions;
  {
    Episode ep(scene, seed, {o.size, o.size});
    NominalPolicy policy(weights, seed);
    while (!ep.done()) {
      const int a = ep.steps() % o.open_loop;
      if (a == 0) policy.query(ep);
      actions.push_back(policy.action(a));
      ep.step(actions.back());
    }
    r.policy_success = ep.success();
    r.policy_length = ep.steps();
  }
  std::mt19937_64 rng(seed ^ 0x7a6e0e7ull);
  std::uniform_real_distribution<float> uni(0.f, 1.f);
  int n =
      r.policy_success ? (uni(rng) < o.takeover_success_share ? 1 : 0) : o.takeovers_per_failure;
  std::vector<int> at;
  for (int i = 0; i < n; ++i)
    at.push_back(std::uniform_int_distribution<int>(0, r.policy_length - 1)(rng));
  std::sort(at.begin(), at.end());
  at.erase(std::unique(at.begin(), at.end()), at.end());
  for (int t : at) {
    Episode ep(scene, seed, {o.size, o.size});
    for (int i = 0; i < t; ++i) ep.step(actions[std::size_t(i)]);  // no rendering
    Expert expert(seed ^ (0x9e3779b97f4a7c15ull * std::uint64_t(t + 1)), expert_config(o));
    expert.take_over(ep.world());
    Demo demo = record_expert(ep, expert, suite, task, seed, o);
    ++r.takeovers;
    if (demo.success) r.kept.push_back(std::move(demo));
  }
  return r;
}

// Reads the whole file back (as the trainer does) and prints what is in it.
void check(const std::string& path) {
  auto t0 = std::chrono::steady_clock::now();
  std::vector<Demo> demos = read_dataset(path);
  double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  long steps = 0;
  for (const auto& d : demos) steps += static_cast<long>(d.steps.size());
  double bytes = static_cast<double>(std::filesystem::file_size(path));
  std::printf("%s: %zu demos, %ld steps, %.1f MB (%.1f KB/demo, %.2f KB/step), read in %.2f s\n",
              path.c_str(), demos.size(), steps, bytes / 1e6,
              demos.empty() ? 0.0 : bytes / 1e3 / demos.size(), steps ? bytes / 1e3 / steps : 0.0,
              secs);
}

// Loads the model a DAgger or takeover run drives with, checking it fits the options.
std::unique_ptr<qualm::model::Weights> load_policy(const std::string& path, const std::string& flag,
                                                   const DatasetOptions& o) {
  if (o.label != "clean")
    throw qualm::tools::UsageError(flag + " needs --label clean (the expert labels)");
  std::unique_ptr<qualm::model::Weights> policy;
  try {
    policy = std::make_unique<qualm::model::Weights>(qualm::model::Weights::load(path));
  } catch (const std::runtime_error& e) {
    throw qualm::tools::UsageError(e.what());
  }
  if (policy->config.image_size != o.size)
    throw qualm::tools::UsageError(flag + " sees " + std::to_string(policy->config.image_size) +
                                   " px images; pass --size " +
                                   std::to_string(policy->config.image_size));
  if (o.open_loop < 1 || o.open_loop > policy->config.horizon)
    throw qualm::tools::UsageError("--open-loop must be in 1.." +
                                   std::to_string(policy->config.horizon));
  return policy;
}

// --takeover-model: episodes_per_task policy rollouts per task (seeds first_seed, ...),
// `threads` at a time, each rollout's kept demos appended in seed order. Resuming skips
// every rollout seed with a demo in the file (a seed whose takeovers all failed is run
// again, deterministically with the same result).
void run_takeovers(const DatasetOptions& o, const SceneLibrary& lib,
                   const std::vector<std::string>& suites) {
  const auto policy = load_policy(o.takeover_model, "--takeover-model", o);
  DatasetWriter writer(o.out, o.size, o.size);
  int total = 0;
  for (const auto& s : suites) total += lib.num_tasks(s) * o.episodes_per_task;
  int done = 0, policy_failures = 0, takeovers = 0, kept = 0, skipped = 0;
  qualm::base::Progress progress("qualm dataset", total, {.quiet = o.quiet});
  auto report = [&] {
    progress.note(std::to_string(policy_failures) + " policy failures, " +
                  std::to_string(takeovers) + " takeovers, " + std::to_string(kept) +
                  " demos kept");
    progress.advance(0);
  };
  for (const auto& suite : suites) {
    for (int task = 0; task < lib.num_tasks(suite); ++task) {
      const Scene scene = lib.scene(suite, task);
      std::vector<std::uint64_t> seeds;
      for (int i = 0; i < o.episodes_per_task; ++i) {
        const std::uint64_t seed = o.first_seed + std::uint64_t(i);
        if (writer.contains(suite, task, seed)) {
          ++done, ++skipped;
          progress.advance();
        } else {
          seeds.push_back(seed);
        }
      }
      std::vector<TakeoverResult> results(seeds.size());
      std::mutex mutex;
      qualm::base::parallel_for(seeds.size(), o.threads, [&](std::size_t i) {
        qualm::eval::use_one_thread_per_query();
        results[i] = takeover_rollout(*policy, scene, suite, task, seeds[i], o);
        std::lock_guard lock(mutex);
        ++done;
        policy_failures += results[i].policy_success ? 0 : 1;
        takeovers += results[i].takeovers;
        kept += int(results[i].kept.size());
        progress.advance();
        report();
      });
      for (const auto& r : results)
        for (const auto& d : r.kept) writer.append(d);
    }
  }
  report();
  progress.finish();
  std::printf(
      "%s: %d demos (%d rollout seeds were already there); %d rollouts, %d policy failures, "
      "%d takeovers, %d finished by the expert and kept\n",
      o.out.c_str(), writer.size(), skipped, done - skipped, policy_failures, takeovers, kept);
}

void run(const DatasetOptions& o) {
  SceneLibrary lib(o.scenes.empty() ? default_scene_directory() : o.scenes);
  const std::vector<std::string>& suites = o.suites;
  for (const auto& s : suites)
    if (!parse_suite_name(s).shifts.empty())
      throw qualm::tools::UsageError("datasets hold nominal suites only, got '" + s + "'");
  if (!o.takeover_model.empty()) {
    if (!o.policy_model.empty())
      throw qualm::tools::UsageError("--takeover-model and --policy-model exclude each other");
    return run_takeovers(o, lib, suites);
  }
  std::unique_ptr<qualm::model::Weights> policy;
  if (!o.policy_model.empty()) policy = load_policy(o.policy_model, "--policy-model", o);
  DatasetWriter writer(o.out, o.size, o.size);
  int total = 0;
  for (const auto& s : suites) total += lib.num_tasks(s) * o.episodes_per_task;
  int done = 0, failed = 0, skipped = 0;
  qualm::base::Progress progress("qualm dataset", total, {.quiet = o.quiet});
  for (const auto& suite : suites) {
    for (int task = 0; task < lib.num_tasks(suite); ++task) {
      Scene scene = lib.scene(suite, task);
      int kept = 0;
      // Seeds first_seed, first_seed+1, ... until episodes_per_task successes (at most
      // 3x attempts); a failed seed is deterministic, so resuming skips the same ones.
      for (std::uint64_t seed = o.first_seed;
           kept < o.episodes_per_task && seed < o.first_seed + 3ull * o.episodes_per_task; ++seed) {
        if (writer.contains(suite, task, seed)) {
          ++kept, ++done, ++skipped;
          progress.advance();
          continue;
        }
        Episode ep(scene, seed, {o.size, o.size});
        Expert expert(seed, expert_config(o));
        std::unique_ptr<DaggerDriver> dagger;
        if (policy)
          dagger = std::make_unique<DaggerDriver>(*policy, o.policy_share, o.open_loop, seed);
        const Demo demo = record_expert(ep, expert, suite, task, seed, o, dagger.get());
        // A DAgger episode is kept whatever its outcome: its states are the policy's
        // mistakes, its labels the expert's way back.
        if (!demo.success && !dagger) {
          ++failed;
          continue;
        }
        writer.append(demo);
        ++kept, ++done;
        progress.advance(1, std::to_string(failed) + " expert failures skipped");
      }
    }
  }
  progress.finish();
  std::printf("%s: %d demos (%d were already there), %d expert failures skipped\n", o.out.c_str(),
              writer.size(), skipped, failed);
}

void add_dataset(CLI::App& app) {
  auto o = std::make_shared<DatasetOptions>();
  app.add_option("--scenes", o->scenes,
                 "Scene directory (default " + default_scene_directory() + ")");
  app.add_option("--suite", o->suites, "Comma-separated nominal suites")
      ->delimiter(',')
      ->capture_default_str();
  app.add_option("--episodes-per-task", o->episodes_per_task, "Successful demos per task")
      ->check(CLI::Range(1, 100000));
  app.add_option("--out", o->out, "Dataset file (appended to and resumed if it exists)");
  app.add_option("--size", o->size, "Image width and height")->check(CLI::Range(8, 256));
  app.add_option("--first-seed", o->first_seed, "First episode seed");
  app.add_option("--noise", o->expert.noise, "Expert action noise (std)")
      ->check(CLI::Range(0.0, 1.0));
  app.add_option("--push-rate", o->expert.push_rate,
                 "Probability per moving step that the expert's executed action is pushed off "
                 "its path for 1..--push-steps steps (0 = no pushes)")
      ->check(CLI::Range(0.0, 1.0))
      ->capture_default_str();
  app.add_option("--push-strength", o->expert.push_strength, "Size of a push, action units")
      ->check(CLI::Range(0.0, 2.0))
      ->capture_default_str();
  app.add_option("--push-steps", o->expert.push_steps, "Longest push, steps")
      ->check(CLI::Range(1, 100))
      ->capture_default_str();
  app.add_option("--detour-rate", o->expert.detour_rate,
                 "Probability per approach (above an object, a destination, a drawer knob) that "
                 "the executed approach stops --detour-min..--detour-max metres off the target, "
                 "then corrects to it; the labels point at the target (0 = no detours)")
      ->check(CLI::Range(0.0, 1.0))
      ->capture_default_str();
  app.add_option("--detour-min", o->expert.detour_min, "Smallest detour, metres")
      ->check(CLI::Range(0.0, 0.2))
      ->capture_default_str();
  app.add_option("--detour-max", o->expert.detour_max, "Largest detour, metres")
      ->check(CLI::Range(0.0, 0.2))
      ->capture_default_str();
  app.add_option("--miss-rate", o->expert.miss_rate,
                 "Probability per grasp that the executed descent goes --miss-min..--miss-max "
                 "metres beside the object and closes on nothing, then the expert reopens and "
                 "retries; the labels point at the object (0 = no misses)")
      ->check(CLI::Range(0.0, 1.0))
      ->capture_default_str();
  app.add_option("--miss-min", o->expert.miss_min, "Smallest miss, metres")
      ->check(CLI::Range(0.0, 0.2))
      ->capture_default_str();
  app.add_option("--miss-max", o->expert.miss_max, "Largest miss, metres")
      ->check(CLI::Range(0.0, 0.2))
      ->capture_default_str();
  app.add_flag("--canonical-grasp-yaw", o->expert.canonical_grasp_yaw,
               "Grasp a box at the one of its two equivalent yaws nearest 0.5 rad, not the one "
               "nearest the gripper's yaw: the same turn direction in every episode "
               "(sim/expert.hpp says why)");
  app.add_option("--label", o->label,
                 "Recorded action: clean (the expert's action before its noise; the noisy one is "
                 "executed) or executed")
      ->check(CLI::IsMember({"clean", "executed"}))
      ->capture_default_str();
  app.add_option("--policy-model", o->policy_model,
                 "DAgger: this model drives --policy-share of the query windows, the expert "
                 "labels every step; episodes are kept whatever their outcome");
  app.add_option("--policy-share", o->policy_share,
                 "With --policy-model: fraction of query windows the policy drives")
      ->check(CLI::Range(0.0, 1.0))
      ->capture_default_str();
  app.add_option("--open-loop", o->open_loop,
                 "With --policy-model: policy actions executed per query")
      ->capture_default_str();
  app.add_option("--takeover-model", o->takeover_model,
                 "Takeover (HG-DAgger): this model drives --episodes-per-task whole episodes per "
                 "task; at seeded steps of each (--takeovers-per-failure if it failed, one with "
                 "probability --takeover-success-share if it succeeded) the episode is replayed "
                 "to that step and the expert finishes it; demos start at the takeover and are "
                 "kept when the expert succeeds (docs/dataset.md)");
  app.add_option("--takeovers-per-failure", o->takeovers_per_failure,
                 "With --takeover-model: takeovers per failed policy episode")
      ->check(CLI::Range(0, 100))
      ->capture_default_str();
  app.add_option("--takeover-success-share", o->takeover_success_share,
                 "With --takeover-model: probability of one takeover in a successful episode")
      ->check(CLI::Range(0.0, 1.0))
      ->capture_default_str();
  app.add_option("--threads", o->threads, "With --takeover-model: rollouts in parallel")
      ->check(CLI::Range(1, 64))
      ->capture_default_str();
  app.add_flag("--check", o->check, "Only read --out back and print its size and read time");
  app.add_flag("-q,--quiet", o->quiet, "No progress lines");
  app.callback([o] {
    try {
      if (o->check) return check(o->out);
      if (o->expert.detour_min > o->expert.detour_max)
        throw qualm::tools::UsageError("--detour-min must not exceed --detour-max");
      if (o->expert.miss_min > o->expert.miss_max)
        throw qualm::tools::UsageError("--miss-min must not exceed --miss-max");
      run(*o);
    } catch (const std::invalid_argument& e) {  // a bad scene or suite name
      throw qualm::tools::UsageError(e.what());
    }
  });
}

qualm::tools::VerbRegistrar reg{"dataset", "Write expert demonstrations for behaviour cloning",
                                add_dataset};

}  // namespace
