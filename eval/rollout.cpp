#include "eval/rollout.hpp"

#include "uq/uncertainty.hpp"

#include <chrono>
#include <cmath>
#include <limits>
#include <stdexcept>

namespace qualm::eval {

model::Observation to_model(const sim::Observation& o, int image_size) {
  model::Observation m;
  m.agentview = o.agentview.pixels.data();
  m.wrist = o.wrist.pixels.data();
  m.image_size = image_size;
  m.proprio = o.proprio;
  m.instruction = o.instruction;
  return m;
}

std::string EpisodeSpec::key() const {
  return suite + "/" + std::to_string(task) + "/" + std::to_string(seed);
}

std::vector<EpisodeSpec> spread_episodes(const sim::SceneLibrary& library, const std::string& suite,
                                         int episodes, std::uint64_t seed_base) {
  const std::string base = suite.substr(0, suite.find('-'));
  const int tasks = library.num_tasks(base);
  if (tasks < 1) throw std::invalid_argument("suite " + suite + " has no tasks");
  std::vector<EpisodeSpec> specs;
  for (int i = 0; i < episodes; ++i) {
    specs.push_back({suite, i % tasks, seed_base + std::uint64_t(i)});
  }
  return specs;
}

namespace {

// u for the first k of K chunks [K, H, d]; k = 1 is measured against the nominal.
double disagreement_first_k(const std::vector<float>& chunks, const std::vector<float>& nominal,
                            int k, int H, int d, std::vector<float>& scratch) {
  const std::size_t chunk = std::size_t(H) * d;
  if (k >= 2) {
    return uq::chunk_disagreement(std::span(chunks.data(), std::size_t(k) * chunk), {k, H, d});
  }
  scratch.assign(nominal.begin(), nominal.end());
  scratch.insert(scratch.end(), chunks.begin(), chunks.begin() + std::ptrdiff_t(chunk));
  return uq::chunk_disagreement(scratch, {2, H, d});
}

struct Trace {
  std::string method;
  int K;
  float sigma;
  int source;  // -1: main state's sampled chunks; 0: main perturbed; e + 1: extra state e
  std::vector<double> u;
};

}  // namespace

EpisodeOutcome run_rollout(const model::Weights& weights, const sim::SceneLibrary& library,
                           const EpisodeSpec& spec, const RolloutConfig& config) {
  const auto t0 = std::chrono::steady_clock::now();
  if (config.open_loop < 1 || config.open_loop > weights.config.horizon) {
    throw std::invalid_argument("open_loop must be in 1..H");
  }
  sim::Episode episode(library, spec.suite, spec.task, spec.seed,
                       {config.image_size, config.image_size});
  const bool sampling = config.head == model::Head::flow;
  model::QueryConfig qc;
  qc.head = config.head;
  qc.K = config.K;
  qc.sigma = config.sigma;
  qc.site_begin = config.site_begin;
  qc.site_end = config.site_end;
  qc.sampling = sampling;
  qc.start_noise_scale = config.start_noise_scale;
  qc.sampled_start_noise_scale = config.sampled_start_noise_scale;
  model::InferenceState state(weights, qc, spec.seed);
  std::vector<model::InferenceState> extras;
  for (float s : config.extra_sigmas) {
    model::QueryConfig e = qc;
    e.sigma = s;
    e.sampling = false;
    extras.emplace_back(weights, e, spec.seed);
  }

  std::vector<Trace> traces;
  for (int k = 1; k <= config.K; ++k) {
    traces.push_back({"perturbation", k, config.sigma, 0, {}});
    if (sampling) traces.push_back({"sampling", k, 0.f, -1, {}});
    for (std::size_t e = 0; e < extras.size(); ++e) {
      traces.push_back({"perturbation", k, config.extra_sigmas[e], int(e) + 1, {}});
    }
  }

  EpisodeOutcome out;
  out.spec = spec;
  out.max_steps = episode.max_steps();
  out.K = config.K;
  out.sigma = config.sigma;
  out.window = config.window;
  out.consistency_window = config.consistency_window;
  model::QueryResult result;
  std::vector<model::QueryResult> extra_results(extras.size());
  std::vector<float> scratch;
  const int H = weights.config.horizon, d = weights.config.action_dim;
  // Consistency compares a chunk's unexecuted steps with the next chunk's first ones; with
  // open_loop == H every planned step is executed, nothing overlaps, and there is no trace.
  const bool consistency = config.open_loop < H;
  std::vector<double> u_consistency;
  std::vector<float> previous_nominal;  // F32 [H, d]: the chunk the robot just executed
  while (!episode.done()) {
    const sim::Observation& obs = episode.observation();
    const model::Observation input = to_model(obs, config.image_size);
    model::query(weights, state, input, result);
    for (std::size_t e = 0; e < extras.size(); ++e) {
      model::query(weights, extras[e], input, extra_results[e]);
    }
    out.query_steps.push_back(episode.steps());
    for (auto& trace : traces) {
      const model::QueryResult& r = trace.source > 0 ? extra_results[trace.source - 1] : result;
      const auto& chunks = trace.source < 0 ? r.sampled : r.perturbed;
      trace.u.push_back(disagreement_first_k(chunks, r.nominal, trace.K, H, d, scratch));
    }
    if (consistency) {
      u_consistency.push_back(
          previous_nominal.empty()
              ? 0.0
              : uq::overlap_disagreement(previous_nominal, result.nominal, config.open_loop, H, d));
      previous_nominal = result.nominal;
    }
    // The robot executes the main state's nominal chunk, open loop.
    for (int a = 0; a < config.open_loop && !episode.done(); ++a) {
      sim::Action action{};
      for (int i = 0; i < d && i < int(action.size()); ++i) {
        action[i] = result.nominal[std::size_t(a) * d + i];
      }
      episode.step(action);
    }
  }
  out.success = episode.success();
  out.length = episode.steps();

  for (auto& trace : traces) {
    const auto windowed = uq::windowed_scores(trace.u, config.window);
    MethodEpisodeScore s;
    s.method = trace.method;
    s.K = trace.K;
    s.sigma = trace.sigma;
    s.full = uq::episode_score(windowed);
    s.early =
        uq::early_episode_score(windowed, out.query_steps, out.max_steps, config.early_fraction);
    out.scores.push_back(s);
    if (trace.K == config.K && trace.method == "perturbation" && trace.sigma == config.sigma) {
      out.window_perturbation = windowed;
      out.chunk_perturbation = trace.u;
    }
    if (trace.K == config.K && trace.method == "sampling") {
      out.window_sampling = windowed;
      out.chunk_sampling = trace.u;
    }
  }
  if (consistency) {
    out.window_consistency = uq::windowed_scores(u_consistency, config.consistency_window);
    out.chunk_consistency = u_consistency;
    out.scores.push_back({"consistency", 0, 0.f, uq::episode_score(out.window_consistency),
                          uq::early_episode_score(out.window_consistency, out.query_steps,
                                                  out.max_steps, config.early_fraction)});
  }
  out.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return out;
}

}  // namespace qualm::eval

namespace qualm::eval {

nlohmann::json to_json(const EpisodeOutcome& o) {
  nlohmann::json scores = nlohmann::json::array();
  auto num = [](double v) { return std::isfinite(v) ? nlohmann::json(v) : nlohmann::json(); };
  for (const auto& s : o.scores) {
    scores.push_back({{"method", s.method},
                      {"K", s.K},
                      {"sigma", s.sigma},
                      {"full", num(s.full)},
                      {"early", num(s.early)}});
  }
  return {{"suite", o.spec.suite},
          {"task", o.spec.task},
          {"seed", o.spec.seed},
          {"success", o.success},
          {"length", o.length},
          {"max_steps", o.max_steps},
          {"K", o.K},
          {"sigma", o.sigma},
          {"window", o.window},
          {"consistency_window", o.consistency_window},
          {"query_steps", o.query_steps},
          {"window_perturbation", o.window_perturbation},
          {"window_sampling", o.window_sampling},
          {"window_consistency", o.window_consistency},
          {"chunk_perturbation", o.chunk_perturbation},
          {"chunk_sampling", o.chunk_sampling},
          {"chunk_consistency", o.chunk_consistency},
          {"scores", scores},
          {"seconds", o.seconds}};
}

EpisodeOutcome outcome_from_json(const nlohmann::json& j) {
  auto num = [](const nlohmann::json& v) {
    return v.is_null() ? -std::numeric_limits<double>::infinity() : v.get<double>();
  };
  EpisodeOutcome o;
  o.spec = {j.at("suite"), j.at("task"), j.at("seed")};
  o.success = j.at("success");
  o.length = j.at("length");
  o.max_steps = j.at("max_steps");
  o.K = j.at("K");
  o.sigma = j.at("sigma");
  // Absent in runs made before per-method windows: both were the paper's 5 then.
  o.window = j.value("window", 5);
  o.consistency_window = j.value("consistency_window", 5);
  o.query_steps = j.at("query_steps").get<std::vector<int>>();
  o.window_perturbation = j.at("window_perturbation").get<std::vector<double>>();
  o.window_sampling = j.at("window_sampling").get<std::vector<double>>();
  // Absent in runs made before the consistency detector.
  if (j.contains("window_consistency"))
    o.window_consistency = j.at("window_consistency").get<std::vector<double>>();
  for (auto [key, trace] : {std::pair{"chunk_perturbation", &o.chunk_perturbation},
                            std::pair{"chunk_sampling", &o.chunk_sampling},
                            std::pair{"chunk_consistency", &o.chunk_consistency}}) {
    if (j.contains(key)) *trace = j.at(key).get<std::vector<double>>();
  }
  for (const auto& s : j.at("scores")) {
    o.scores.push_back(
        {s.at("method"), s.at("K"), s.at("sigma"), num(s.at("full")), num(s.at("early"))});
  }
  o.seconds = j.value("seconds", 0.0);
  return o;
}

}  // namespace qualm::eval
