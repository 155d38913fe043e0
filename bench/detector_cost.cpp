// bench_detector_cost: what each failure detector costs the policy service per query, on
// a shipped model's real weights, in one process with the configurations interleaved
// (round r runs A, B, C, ... in turn; the median over rounds is reported), so the CPU's
// clock and the machine's load hit every configuration alike.
//
//   build/bench/bench_detector_cost --model models/flow-kp3.qvla [--rounds 30] [--json F]
//
// Configurations (one query = one policy call of the uncertainty deployment):
//  - policy alone (K = 0): the nominal chunk the robot executes. The consistency detector
//    adds no model call: its cost is this plus one overlap comparison (timed too);
//  - perturbation: nominal + K perturbed chunks (sampling off);
//  - perturbation + sampling: nominal + K perturbed + K sampled chunks (how `qualm eval`
//    and the deployed policy service query; the fused detector needs all of them);
//  - sampling alone is not a configuration of the model (its perturbed rows are always
//    computed); it is derived as policy + (perturbation + sampling - perturbation).
// The fusion itself (three p-values and a sum of logs) is timed beside them.
#include "base/cli.hpp"
#include "model/build_info.hpp"
#include "model/layers.hpp"
#include "model/rng.hpp"
#include "model/vla.hpp"
#include "model/weights.hpp"
#include "uq/fusion.hpp"
#include "uq/uncertainty.hpp"

#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <fstream>
#include <string>
#include <vector>

namespace qm = qualm::model;

namespace {

struct Config {
  std::string name;
  qm::QueryConfig query;
  std::vector<double> ms;  // one per round
};

double median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v.empty() ? 0.0 : v[v.size() / 2];
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"Per-query cost of each failure detector on the policy (interleaved rounds)"};
  std::string model_path = "models/flow-kp3.qvla", json_path;
  int rounds = 30, per_round = 5, K = 5;
  app.add_option("--model", model_path, "weights file")->capture_default_str();
  app.add_option("--rounds", rounds, "interleaved rounds")
      ->capture_default_str()
      ->check(CLI::Range(3, 10000));
  app.add_option("--queries", per_round, "queries per configuration per round")
      ->capture_default_str()
      ->check(CLI::Range(1, 1000));
  app.add_option("--K", K, "perturbed / sampled chunks")
      ->capture_default_str()
      ->check(CLI::Range(1, 64));
  app.add_option("--json", json_path, "also write the figures as JSON");
  if (auto code = qualm::base::parse(app, argc, argv, "bench_detector_cost")) return *code;

  const qm::Weights weights = qm::Weights::load(model_path);
  const auto& c = weights.config;
  // A fixed observation: speed does not depend on pixel values.
  qm::Rng rng(3);
  std::vector<std::uint8_t> image(std::size_t(c.image_size) * c.image_size * 3);
  for (auto& p : image) p = std::uint8_t(rng.below(256));
  qm::Observation obs;
  obs.agentview = image.data();
  obs.wrist = image.data();
  obs.image_size = c.image_size;
  obs.proprio = {0.1f, -0.2f, 0.3f, 0, 0, 0.5f, 0.01f, 0.01f};
  obs.instruction = "put the bowl on the plate";

  std::vector<Config> configs(3);
  configs[0].name = "policy alone (K=0)";
  configs[0].query.K = 0;
  configs[0].query.sampling = false;
  configs[1].name = "perturbation";
  configs[1].query.K = K;
  configs[1].query.sampling = false;
  configs[2].name = "perturbation + sampling";
  configs[2].query.K = K;
  configs[2].query.sampling = c.flow_head;
  for (auto& cfg : configs) cfg.query.head = c.flow_head ? qm::Head::flow : qm::Head::l1;

  std::vector<qm::InferenceState> states;
  for (const auto& cfg : configs) states.emplace_back(weights, cfg.query, 1);
  qm::QueryResult result;
  for (std::size_t i = 0; i < configs.size(); ++i)  // warm-up: allocations, caches
    for (int q = 0; q < 3; ++q) qm::query(weights, states[i], obs, result);

  // The two detectors' own arithmetic, on chunks of the model's shape.
  const int H = c.horizon, d = c.action_dim;
  std::vector<float> previous(std::size_t(H) * d, 0.1f), current(previous.size(), 0.2f);
  std::vector<double> reference(400);
  for (std::size_t i = 0; i < reference.size(); ++i) reference[i] = 0.001 * double(i);
  const qualm::uq::Fusion fusion(
      {{"perturbation", reference}, {"sampling", reference}, {"consistency", reference}},
      qualm::uq::FusionRule::fisher);
  std::vector<double> overlap_us, fusion_us;

  for (int r = 0; r < rounds; ++r) {
    for (std::size_t i = 0; i < configs.size(); ++i) {
      const auto t0 = std::chrono::steady_clock::now();
      for (int q = 0; q < per_round; ++q) qm::query(weights, states[i], obs, result);
      const auto t1 = std::chrono::steady_clock::now();
      configs[i].ms.push_back(std::chrono::duration<double, std::milli>(t1 - t0).count() /
                              per_round);
    }
    constexpr int kReps = 10000;
    double sink = 0;
    auto t0 = std::chrono::steady_clock::now();
    for (int q = 0; q < kReps; ++q)
      sink += qualm::uq::overlap_disagreement(previous, current, 4, H, d);
    auto t1 = std::chrono::steady_clock::now();
    overlap_us.push_back(std::chrono::duration<double, std::micro>(t1 - t0).count() / kReps);
    t0 = std::chrono::steady_clock::now();
    for (int q = 0; q < kReps; ++q) {
      const double scores[3] = {0.2 + 1e-6 * q, 0.1, 0.05};
      sink += fusion.statistic(scores);
    }
    t1 = std::chrono::steady_clock::now();
    fusion_us.push_back(std::chrono::duration<double, std::micro>(t1 - t0).count() / kReps);
    if (sink == -1.0) std::puts("");  // keeps the loops
  }

  const double policy = median(configs[0].ms), pert = median(configs[1].ms),
               both = median(configs[2].ms);
  const double sampling = c.flow_head ? policy + (both - pert) : 0.0;
  const double overlap_ms = median(overlap_us) / 1000.0, fusion_ms = median(fusion_us) / 1000.0;
  auto spread = [](const std::vector<double>& v) {
    return *std::max_element(v.begin(), v.end()) / *std::min_element(v.begin(), v.end());
  };
  std::printf("bench_detector_cost: %s, K=%d, %s, %d thread(s), %d rounds x %d queries\n",
              model_path.c_str(), K, qm::build_isa().c_str(), qm::threads(), rounds, per_round);
  std::printf("CPU: %s\n", qm::cpu_model().c_str());
  std::printf("%-34s %10s %12s\n", "detector", "ms/query", "x policy");
  std::printf("%-34s %10.3f %12.2f\n", "policy alone (no detector)", policy, 1.0);
  std::printf("%-34s %10.3f %12.2f\n", "consistency", policy + overlap_ms,
              (policy + overlap_ms) / policy);
  std::printf("%-34s %10.3f %12.2f\n", "perturbation", pert, pert / policy);
  if (c.flow_head) {
    std::printf("%-34s %10.3f %12.2f   (derived)\n", "sampling", sampling, sampling / policy);
    std::printf("%-34s %10.3f %12.2f\n", "fused (perturbation+sampling+cons.)",
                both + overlap_ms + fusion_ms, (both + overlap_ms + fusion_ms) / policy);
  } else {
    std::printf("%-34s %10.3f %12.2f\n", "fused (perturbation+consistency)",
                pert + overlap_ms + fusion_ms, (pert + overlap_ms + fusion_ms) / policy);
  }
  std::printf(
      "overlap comparison %.2f us, fusion %.2f us; spread (max/min over rounds): "
      "policy %.2f, perturbation %.2f, both %.2f\n",
      overlap_ms * 1000, fusion_ms * 1000, spread(configs[0].ms), spread(configs[1].ms),
      spread(configs[2].ms));
  if (!json_path.empty()) {
    const nlohmann::json j = {
        {"model", model_path},
        {"K", K},
        {"build_isa", qm::build_isa()},
        {"cpu_model", qm::cpu_model()},
        {"threads", qm::threads()},
        {"ms_per_query",
         {{"policy", policy},
          {"consistency", policy + overlap_ms},
          {"perturbation", pert},
          {"sampling", c.flow_head ? nlohmann::json(sampling) : nlohmann::json()},
          {"fused", (c.flow_head ? both : pert) + overlap_ms + fusion_ms}}}};
    std::ofstream(json_path) << j.dump(2) << "\n";
  }
  return 0;
}
