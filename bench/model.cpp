// bench_model: the reference VLA's speed, next to an Eigen GEMM peak measured in the same
// run (same library, same compiler flags, same threads).
//
//   build-model/bench/bench_model                         # all
//   build-model/bench/bench_model --benchmark_filter=Query
//
// Figures: one uncertainty query (flow head, K = 5, perturbation + sampling, 10 Euler
// steps) in ms; its GFLOP/s and the fraction of the GEMM peak; a training step's samples/s.
// The model has random weights (speed does not depend on their values) in the default
// architecture, with patch 8 (the design's default) and patch 16 (the shipped models').
#include "model/layers.hpp"
#include "model/rng.hpp"
#include "model/trainer.hpp"
#include "model/vla.hpp"
#include "model/weights.hpp"

#include <benchmark/benchmark.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <vector>

namespace qm = qualm::model;

namespace {

double g_gemm_peak = 0;  // GFLOP/s, from BM_GemmPeak

int threads() { return qm::threads(); }

qm::AlignedVector<float> random_buffer(std::size_t n, std::uint64_t seed) {
  qm::Rng r(seed);
  qm::AlignedVector<float> v(n);
  for (auto& x : v) x = float(r.normal());
  return v;
}

// Peak: a large square float GEMM through the model's own linear layer (Eigen).
void BM_GemmPeak(benchmark::State& state) {
  const int n = static_cast<int>(state.range(0));
  auto a = random_buffer(std::size_t(n) * n, 1), b = random_buffer(std::size_t(n) * n, 2);
  qm::AlignedVector<float> c(std::size_t(n) * n);
  for (auto _ : state) {
    qm::linear_forward<float>(c.data(), a.data(), b.data(), nullptr, n, n, n);
    benchmark::DoNotOptimize(c.data());
  }
  const double flops = 2.0 * n * n * n;
  state.counters["GFLOP/s"] =
      benchmark::Counter(flops * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
  state.counters["threads"] = threads();
}

// The model's typical GEMM: all 1 + K backbone sequences through fc1 (rows × 128 → 512).
void BM_GemmModelShape(benchmark::State& state) {
  const int rows = static_cast<int>(state.range(0)), D = 128, F = 512;
  auto a = random_buffer(std::size_t(rows) * D, 3), w = random_buffer(std::size_t(D) * F, 4);
  qm::AlignedVector<float> c(std::size_t(rows) * F);
  for (auto _ : state) {
    qm::linear_forward<float>(c.data(), a.data(), w.data(), nullptr, rows, D, F);
    benchmark::DoNotOptimize(c.data());
  }
  state.counters["GFLOP/s"] =
      benchmark::Counter(2.0 * rows * D * F * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
}

struct QueryFixture {
  qm::Weights w;
  std::vector<std::uint8_t> img;
  qm::Observation obs;
  QueryFixture(int patch, int keypoints) {
    qm::ModelConfig c;
    c.patch = patch;
    c.keypoints = keypoints;
    w = qm::Weights::init(c, qm::Vocabulary::build({"put the red block in the bowl"}), 5);
    img = std::vector<std::uint8_t>(64 * 64 * 3);
    qm::Rng r(7);
    for (auto& p : img) p = std::uint8_t(r.below(256));
    obs.agentview = obs.wrist = img.data();
    obs.image_size = 64;
    obs.instruction = "put the red block in the bowl";
  }
};

// Arguments: patch, head (0 flow, 1 l1), K, keypoints (0 = no stem).
void BM_Query(benchmark::State& state) {
  QueryFixture f(static_cast<int>(state.range(0)), static_cast<int>(state.range(3)));
  qm::QueryConfig q;
  q.head = state.range(1) ? qm::Head::l1 : qm::Head::flow;
  q.K = static_cast<int>(state.range(2));
  q.sigma = 0.25f;
  qm::InferenceState st(f.w, q, 1);
  qm::QueryResult r;
  qm::query(f.w, st, f.obs, r);  // warm-up
  const auto t0 = std::chrono::steady_clock::now();
  for (auto _ : state) {
    qm::query(f.w, st, f.obs, r);
    benchmark::DoNotOptimize(r.nominal.data());
  }
  const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  const double flops = qm::query_flops(f.w.config, q);
  const double gflops = state.iterations() * flops * 1e-9 / secs;
  state.counters["ms/query"] = secs * 1e3 / double(state.iterations());
  state.counters["frac_of_peak"] = g_gemm_peak > 0 ? gflops / g_gemm_peak : 0;
  state.counters["GFLOP/s"] =
      benchmark::Counter(flops * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
  state.counters["GFLOP/query"] = flops * 1e-9;
  state.counters["threads"] = threads();
  state.SetLabel(std::string(qm::head_name(q.head)) + " patch " + std::to_string(state.range(0)) +
                 " K " + std::to_string(q.K) + " keypoints " + std::to_string(state.range(3)));
}

// One training step (forward + backward + no optimizer) on a batch; samples/s.
// Arguments: patch, batch, keypoints, shards (data parallelism, model/trainer.hpp: with
// QUALM_MODEL_THREADS=2, shards 2 against 1 is the gain of splitting the batch over the
// threads instead of each product).
void BM_TrainStep(benchmark::State& state) {
  qm::ModelConfig c;
  c.patch = static_cast<int>(state.range(0));
  c.keypoints = static_cast<int>(state.range(2));
  const int B = static_cast<int>(state.range(1));
  const auto w = qm::Weights::init(c, qm::Vocabulary::build({"a b c"}), 1);
  qm::ShardedGraph g(c, w.tensors, B, static_cast<int>(state.range(3)));
  qm::Batch<float> b;
  b.B = B;
  qm::Rng r(3);
  auto fill = [&](qm::AlignedVector<float>& v, std::size_t n) {
    v.resize(n);
    for (auto& x : v) x = float(r.normal() * 0.5);
  };
  fill(b.patches, std::size_t(B) * c.cameras * c.patches_per_camera() * c.patch_dim());
  fill(b.proprio, std::size_t(B) * 8);
  fill(b.actions, std::size_t(B) * c.horizon * 7);
  fill(b.noise, std::size_t(B) * c.horizon * 7);
  b.time.assign(B, 0.5f);
  b.words.assign(std::size_t(B) * c.max_words, 2);
  qm::AlignedVector<float> grad(w.data.size());
  const auto t0 = std::chrono::steady_clock::now();
  for (auto _ : state) {
    std::fill(grad.begin(), grad.end(), 0.0f);
    benchmark::DoNotOptimize(g.run(w.data.data(), grad.data(), b));
  }
  const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  state.counters["samples/s"] =
      benchmark::Counter(B, benchmark::Counter::kIsIterationInvariantRate);
  // 3 × forward (model/vla.hpp). Its fraction of the GEMM peak bounds how much faster any
  // implementation of this step could run on this machine (docs/model.md, LibTorch peer).
  const double flops = qm::train_step_flops(c, B);
  state.counters["GFLOP/step"] = flops * 1e-9;
  state.counters["frac_of_peak"] =
      g_gemm_peak > 0 ? state.iterations() * flops * 1e-9 / secs / g_gemm_peak : 0;
  state.counters["threads"] = threads();
  state.counters["shards"] = g.shards();
}

}  // namespace

BENCHMARK(BM_GemmPeak)->Arg(512)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_GemmModelShape)
    ->Arg(6 * 145)
    ->Arg(6 * 49)
    ->Unit(benchmark::kMicrosecond)
    ->UseRealTime();
BENCHMARK(BM_Query)
    ->Args({16, 0, 5, 0})
    ->Args({16, 0, 5, 16})
    ->Args({8, 0, 5, 0})
    ->Args({16, 1, 5, 16})
    ->Args({16, 0, 2, 16})
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK(BM_TrainStep)
    ->Args({16, 32, 0, 1})
    ->Args({16, 32, 16, 1})
    ->Args({16, 32, 16, 2})
    ->Args({8, 32, 0, 1})
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();

int main(int argc, char** argv) {
  benchmark::Initialize(&argc, argv);
  qm::threads();  // QUALM_MODEL_THREADS (default 1)
  // The GEMM peak first, so the query's fraction of it can be printed in the same run.
  {
    const int n = 512;
    auto a = random_buffer(std::size_t(n) * n, 1), b = random_buffer(std::size_t(n) * n, 2);
    qm::AlignedVector<float> c(std::size_t(n) * n);
    qm::linear_forward<float>(c.data(), a.data(), b.data(), nullptr, n, n, n);
    double best = 0;
    for (int rep = 0; rep < 5; ++rep) {
      const auto t0 = std::chrono::steady_clock::now();
      for (int i = 0; i < 4; ++i)
        qm::linear_forward<float>(c.data(), a.data(), b.data(), nullptr, n, n, n);
      const double dt =
          std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
      best = std::max(best, 4 * 2.0 * n * n * n / dt * 1e-9);
    }
    g_gemm_peak = best;
    std::printf("Eigen GEMM peak (512^3 float, %d threads): %.1f GFLOP/s\n", threads(),
                g_gemm_peak);
  }
  benchmark::RunSpecifiedBenchmarks();
  benchmark::Shutdown();
  return 0;
}
