// `qualm sim`: run simulated episodes (one with a video, or many with a success summary),
// or list suites, tasks and shifts.
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <memory>
#include <random>
#include <sstream>
#include <string>
#include <vector>

#include "eval/rollout.hpp"
#include "model/vla.hpp"
#include "model/weights.hpp"
#include "sim/episode.hpp"
#include "sim/expert.hpp"
#include "sim/media.hpp"
#include "sim/scene.hpp"
#include "tools/qualm/verbs.hpp"

namespace {

using namespace qualm::sim;

struct SimOptions {
  std::string scenes;
  std::string suite = "goal";
  int task = 0;
  std::uint64_t seed = 0;
  std::string policy = "expert";
  std::string model;  // weights file for --policy model
  int open_loop = 4;  // actions of the model's chunk executed per query
  int K = 5;          // as `qualm eval run`
  float sigma = 0.25f;
  float start_noise = qualm::model::kDeployedStartNoise;
  bool trace = false;
  std::string video;
  std::string strip;
  int size = 128;
  int episodes = 0;
  bool summary = false;
  bool list = false;
  int only_task = -1;
};

std::vector<std::string> split(const std::string& s, char sep) {
  std::vector<std::string> out;
  std::stringstream ss(s);
  std::string item;
  while (std::getline(ss, item, sep))
    if (!item.empty()) out.push_back(item);
  return out;
}

Action policy_action(const std::string& policy, Expert& expert, Episode& ep, std::mt19937_64& rng) {
  if (policy == "expert") return expert.act(ep.world());
  if (policy == "zero") return Action{0, 0, 0, 0, 0, 0, -1};
  std::uniform_real_distribution<float> u(-1.f, 1.f);
  Action a;
  for (auto& x : a) x = u(rng);
  return a;
}

void list(const SceneLibrary& lib) {
  std::printf("shifts:");
  for (const auto& s : lib.shifts()) std::printf(" %s", s.c_str());
  std::printf("   (compose as suite-shift[+shift], e.g. goal-pos+env)\n");
  for (const auto& suite : lib.suites()) {
    Scene s0 = lib.scene(suite, 0);
    std::printf("\nsuite %s (%d tasks, max %d steps)\n", suite.c_str(), lib.num_tasks(suite),
                s0.max_steps);
    for (int t = 0; t < lib.num_tasks(suite); ++t) {
      Scene s = lib.scene(suite, t);
      std::printf("  %d  %-26s %s\n", t, s.task_name.c_str(), s.instructions[0].c_str());
    }
  }
}

// A learned policy: executes the nominal chunk of the model, `open_loop` actions per query
// (as qualm-robot and qualm eval do). The query computes K perturbed and sampled chunks
// like `qualm eval run` (same defaults), because they draw from the episode's random
// stream: with the same K, sigma and start noise, an episode here is the evaluation's
// episode.
class ModelPolicy {
 public:
  // `query` gives K, sigma and the start noise; its head and sampling follow the weights
  // (the flow head when the model has one, as `qualm eval run`).
  ModelPolicy(const std::string& path, int open_loop, const qualm::model::QueryConfig& query,
              std::uint64_t seed)
      : weights_(qualm::model::Weights::load(path)),
        state_(weights_, for_weights(weights_, query), seed),
        open_loop_(open_loop) {
    if (open_loop < 1 || open_loop > weights_.config.horizon)
      throw std::invalid_argument("--open-loop must be in 1.." +
                                  std::to_string(weights_.config.horizon));
  }
  int image_size() const { return weights_.config.image_size; }

  Action act(Episode& ep, bool trace) {
    if (next_ >= open_loop_) next_ = 0;
    if (next_ == 0) {
      const Observation& obs = ep.observation();
      const qualm::model::Observation in = qualm::eval::to_model(obs, image_size());
      // With a waypoint head, the trace also shows where the model aims (from the
      // nominal sequence, the first block of "backbone.norm").
      Eigen::Vector3f aim = Eigen::Vector3f::Constant(NAN);
      qualm::model::Observer see_aim;
      if (trace && weights_.config.waypoint_head)
        see_aim = [&](const char* name, int, const float* data, int, int) {
          if (std::strcmp(name, "backbone.norm") != 0) return;
          const auto wp = qualm::model::waypoint_from_memory(weights_, data);
          aim = Eigen::Vector3f(wp[0], wp[1], wp[2]);
        };
      qualm::model::query(weights_, state_, in, result_, see_aim);
      if (trace) {
        const WorldState st = ep.world().state();
        const float* a = result_.nominal.data();
        // The object of the first goal that names one (drawer goals name a fixture): how
        // far the gripper is from what it should pick is the first thing a failure asks.
        Eigen::Vector3f target = Eigen::Vector3f::Constant(NAN);
        for (const auto& g : ep.world().scene().goal) {
          for (const auto& o : st.objects)
            if (o.name == g.a) target = o.position;
          if (!std::isnan(target.x())) break;
        }
        std::printf(
            "step %3d tcp %6.3f %6.3f %6.3f yaw %5.2f fingers %.3f %.3f grasped %-10s "
            "target %6.3f %6.3f %6.3f a0 %5.2f %5.2f %5.2f %5.2f g %5.2f\n",
            ep.steps(), st.tcp.x(), st.tcp.y(), st.tcp.z(), st.yaw, st.finger[0], st.finger[1],
            st.grasped.empty() ? "-" : st.grasped.c_str(), target.x(), target.y(), target.z(), a[0],
            a[1], a[2], a[5], a[6]);
        if (weights_.config.waypoint_head) {
          const Eigen::Vector3f p = st.tcp + aim;
          std::printf("         aim %6.3f %6.3f %6.3f (the model's waypoint)\n", p.x(), p.y(),
                      p.z());
        }
      }
    }
    Action action{};
    const int d = result_.d;
    for (int i = 0; i < d && i < int(action.size()); ++i)
      action[i] = result_.nominal[std::size_t(next_) * d + i];
    ++next_;
    return action;
  }

 private:
  static qualm::model::QueryConfig for_weights(const qualm::model::Weights& w,
                                               qualm::model::QueryConfig q) {
    q.head = w.config.flow_head ? qualm::model::Head::flow : qualm::model::Head::l1;
    q.sampling = q.head == qualm::model::Head::flow;
    return q;
  }
  qualm::model::Weights weights_;
  qualm::model::InferenceState state_;
  qualm::model::QueryResult result_;
  int open_loop_;
  int next_ = 0;
};

void run_one(const SceneLibrary& lib, const SimOptions& o) {
  std::unique_ptr<ModelPolicy> model;
  if (o.policy == "model") {
    if (o.model.empty()) throw qualm::tools::UsageError("--policy model needs --model FILE");
    try {
      qualm::model::QueryConfig query;
      query.K = o.K;
      query.sigma = o.sigma;
      query.start_noise_scale = o.start_noise;
      model = std::make_unique<ModelPolicy>(o.model, o.open_loop, query, o.seed);
    } catch (const std::runtime_error& e) {
      throw qualm::tools::UsageError(e.what());
    }
  }
  // A model sees images at its training size; the video shows what it saw.
  const int size = model ? model->image_size() : o.size;
  ObsConfig cfg{size, size};
  Episode ep(lib, o.suite, o.task, o.seed, cfg);
  Expert expert(o.seed);
  std::mt19937_64 rng(o.seed);
  bool need_frames = !o.video.empty() || !o.strip.empty();
  std::vector<Rgb8Image> frames;
  if (need_frames) frames.push_back(compose_frame(ep.observation()));
  while (!ep.done()) {
    ep.step(model ? model->act(ep, o.trace) : policy_action(o.policy, expert, ep, rng));
    if (need_frames) frames.push_back(compose_frame(ep.observation()));
  }
  std::printf("%s task %d (%s) seed %llu: %s after %d steps\n  \"%s\"\n", o.suite.c_str(), o.task,
              ep.scene().task_name.c_str(), static_cast<unsigned long long>(o.seed),
              ep.success() ? "SUCCESS" : "failure", ep.steps(), ep.instruction().c_str());
  if (!o.video.empty()) {
    write_video(o.video, frames);
    std::printf("  wrote %s (%zu frames)\n", o.video.c_str(), frames.size());
  }
  if (!o.strip.empty()) {
    // Four moments of the episode, stacked vertically: start, 1/3, 2/3, end.
    std::vector<Rgb8Image> picks;
    for (int k = 0; k < 4; ++k) picks.push_back(frames[(frames.size() - 1) * k / 3]);
    write_png_strip(o.strip, picks);
    std::printf("  wrote %s\n", o.strip.c_str());
  }
}

// First frames of the same (task, seed) in several suites, stacked: what the shifts change.
void compare_suites(const SceneLibrary& lib, const SimOptions& o) {
  std::vector<Rgb8Image> rows;
  for (const auto& suite : split(o.suite, ',')) {
    Episode ep(lib, suite, o.task, o.seed, {o.size, o.size});
    Observation obs = ep.observation();
    obs.instruction = suite + ": " + obs.instruction;
    rows.push_back(compose_frame(obs));
  }
  write_png_strip(o.strip, rows);
  std::printf("wrote %s (%zu suites)\n", o.strip.c_str(), rows.size());
}

void run_summary(const SceneLibrary& lib, const SimOptions& o) {
  int episodes = o.episodes > 0 ? o.episodes : 100;
  std::printf("%-18s %8s %8s %8s %10s %9s\n", "suite", "episodes", "success", "rate", "mean_steps",
              "seconds");
  for (const auto& suite : split(o.suite, ',')) {
    int ntasks = lib.num_tasks(suite);
    int ok = 0;
    long steps = 0;
    auto t0 = std::chrono::steady_clock::now();
    std::vector<int> fails(ntasks, 0);
    for (int i = 0; i < episodes; ++i) {
      int task = o.only_task >= 0 ? o.only_task : i % ntasks;
      std::uint64_t seed = o.seed + static_cast<std::uint64_t>(i / ntasks);
      Scene scene = lib.scene(suite, task);
      World world(scene, seed);
      Expert expert(seed);
      std::mt19937_64 rng(seed);
      int n = 0;
      bool success = false;
      // No rendering: the expert sees the state; a learned policy would use Episode.
      while (n < scene.max_steps) {
        Action a;
        if (o.policy == "expert")
          a = expert.act(world);
        else if (o.policy == "zero")
          a = Action{0, 0, 0, 0, 0, 0, -1};
        else {
          std::uniform_real_distribution<float> u(-1.f, 1.f);
          for (auto& x : a) x = u(rng);
        }
        world.step(a);
        ++n;
        if (world.success()) {
          success = true;
          break;
        }
      }
      ok += success;
      if (!success) ++fails[task];
      steps += n;
    }
    double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    std::printf("%-18s %8d %8d %7.1f%% %10.1f %9.2f", suite.c_str(), episodes, ok,
                100.0 * ok / episodes, static_cast<double>(steps) / episodes, secs);
    std::string f;
    for (int t = 0; t < ntasks; ++t)
      if (fails[t]) f += " t" + std::to_string(t) + ":" + std::to_string(fails[t]);
    std::printf("%s%s\n", f.empty() ? "" : "   failures", f.c_str());
    std::fflush(stdout);
  }
}

void add_sim(CLI::App& app) {
  auto o = std::make_shared<SimOptions>();
  app.add_option("--scenes", o->scenes,
                 "Scene directory (default " + default_scene_directory() + ")");
  app.add_option("--suite", o->suite,
                 "Suite name, e.g. goal, goal-env, goal-pos+env (comma list with --summary)");
  app.add_option("--task", o->task, "Task index within the suite");
  app.add_option("--seed", o->seed, "Episode seed (with --summary: the first seed)");
  app.add_option("--policy", o->policy, "expert | zero | random | model (with --model)")
      ->check(CLI::IsMember({"expert", "zero", "random", "model"}));
  app.add_option("--model", o->model,
                 "Weights file for --policy model (one episode, not --summary)");
  app.add_option("--open-loop", o->open_loop, "With --policy model: actions executed per query");
  app.add_option("--K", o->K, "With --policy model: perturbed/sampled chunks per query (as eval)")
      ->check(CLI::Range(1, 64));
  app.add_option("--sigma", o->sigma, "With --policy model: perturbation scale (as eval)")
      ->check(CLI::Range(0.0, 10.0));
  app.add_option(
         "--start-noise", o->start_noise,
         "With --policy model, flow head: std of the executed chunk's start noise (as eval)")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 4.0));
  app.add_flag("--trace", o->trace,
               "With --policy model: print the state and action at each query");
  app.add_option("--video", o->video,
                 "Write the episode as an MP4 (*.mp4) or PNG frames (a directory)");
  app.add_option(
      "--strip", o->strip,
      "Write a PNG strip of 4 moments of the episode (several suites: their first frames)");
  app.add_option("--size", o->size, "Image size for --video/--strip (pixels, both cameras)")
      ->check(CLI::Range(16, 256));
  app.add_option("--episodes", o->episodes,
                 "With --summary: episodes per suite (tasks round-robin)");
  app.add_flag("--summary", o->summary, "Run many episodes per suite and print success rates");
  app.add_flag("--list", o->list, "List suites, tasks and shifts");
  app.add_option("--only-task", o->only_task, "With --summary: run only this task");
  app.callback([o] {
    std::string dir = o->scenes.empty() ? default_scene_directory() : o->scenes;
    std::unique_ptr<SceneLibrary> lib;
    try {
      lib = std::make_unique<SceneLibrary>(dir);
    } catch (const std::runtime_error& e) {
      throw qualm::tools::UsageError(e.what());
    }
    try {
      if (o->list) return list(*lib);
      if (o->summary && o->policy == "model")
        throw qualm::tools::UsageError(
            "--summary runs scripted policies; use `qualm eval run` for a model");
      if (o->summary) return run_summary(*lib, *o);
      if (o->suite.find(',') != std::string::npos) {
        if (o->strip.empty())
          throw qualm::tools::UsageError("several suites need --summary or --strip");
        return compare_suites(*lib, *o);
      }
      run_one(*lib, *o);
    } catch (const std::invalid_argument& e) {
      throw qualm::tools::UsageError(e.what());
    }
  });
}

qualm::tools::VerbRegistrar reg{"sim", "Run simulated episodes, write videos, list suites",
                                add_sim};

}  // namespace
