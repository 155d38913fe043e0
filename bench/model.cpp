// bench_model: the reference VLA's speed and thread scaling, next to a GEMM peak measured
// in the same run (same library, same compiler flags, same thread count). The peak is a
// 512^3 float product through model::linear_forward, which runs the kernel of
// model/gemm.hpp: the fastest GEMM this machine has (it matches OpenBLAS's sgemm and beats
// Eigen's by about 1.4x on AVX-512, bench_torch_peer), so the fractions are of the machine's
// limit, not of a slower library's.
//
//   build/bench/bench_model [--blocks 12] [--queries 20] [--threads 1,2]
//                           [--model models/flow-kp3.qvla] [--json PATH]
//   build/bench/bench_model --gbench [--benchmark_filter=Query]   # the per-shape benchmarks
//
// Default: one process measures every thread count, in interleaved blocks (block b runs
// 1 thread, then 2 threads, ...; qualm::model::set_threads switches between them), so a
// change in the machine's load hits every thread count alike. Each block, per thread
// count: a 512^3 float GEMM through the model's linear_forward (4 calls), 20 uncertainty
// queries (--queries; flow head, K = 5, perturbation + sampling, 10 Euler steps) and 2 training
// steps (batch 32, forward + backward, flow + L1, split over one shard per thread as `qualm train
// --shards N`). Printed per thread count: the median query time over the blocks, its spread
// (slowest block / fastest block), the GEMM peak (best block: a peak is what the machine
// can do, so best-of is its honest figure; the median is printed beside it), the query's
// and the step's fraction of that peak, and the 2-thread / 1-thread speed-ups.
//
// A training step with S > 1 shards runs S threads (one per shard, each single-threaded:
// OpenMP nesting is off, model/trainer.cpp ShardedGraph::run) whatever the model thread
// count; with one shard it runs threads() threads inside each product. Its fraction is of
// the peak at the thread count it actually uses.
//
// --gbench runs the Google Benchmark shapes instead (patch 8, L1, K = 2, model-shape GEMMs);
// their frac_of_peak is against the best-of-5 GEMM peak at the thread count each one uses.
// The query's figures use the shipped model's weights when --model exists (speed depends on
// the shape, not the values), else random weights of the default kp architecture.
#include "model/build_info.hpp"
#include "model/layers.hpp"
#include "model/rng.hpp"
#include "model/trainer.hpp"
#include "model/vla.hpp"
#include "model/weights.hpp"

#include <benchmark/benchmark.h>
#include <nlohmann/json.hpp>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <map>
#include <memory>
#include <string>
#include <thread>
#include <vector>

namespace qm = qualm::model;

namespace {

using Clock = std::chrono::steady_clock;

double seconds_since(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

qm::AlignedVector<float> random_buffer(std::size_t n, std::uint64_t seed) {
  qm::Rng r(seed);
  qm::AlignedVector<float> v(n);
  for (auto& x : v) x = float(r.normal());
  return v;
}

// GFLOP/s of `calls` 512^3 float GEMMs through the model's linear layer at the current
// thread count (one warm-up call first).
double gemm_gflops(int calls) {
  constexpr int n = 512;
  static const auto a = random_buffer(std::size_t(n) * n, 1);
  static const auto b = random_buffer(std::size_t(n) * n, 2);
  static qm::AlignedVector<float> c(std::size_t(n) * n);
  qm::linear_forward<float>(c.data(), a.data(), b.data(), nullptr, n, n, n);
  const auto t0 = Clock::now();
  for (int i = 0; i < calls; ++i)
    qm::linear_forward<float>(c.data(), a.data(), b.data(), nullptr, n, n, n);
  return calls * 2.0 * n * n * n / seconds_since(t0) * 1e-9;
}

// Best-of-5 GEMM peak at `n` threads, measured once per thread count (for --gbench).
double peak_at(int n) {
  static std::map<int, double> peaks;
  auto it = peaks.find(n);
  if (it != peaks.end()) return it->second;
  const int before = qm::threads();
  qm::set_threads(n);
  double best = 0;
  for (int rep = 0; rep < 5; ++rep) best = std::max(best, gemm_gflops(4));
  qm::set_threads(before);
  return peaks[n] = best;
}

// Threads a training step of `shards` shards uses (see the header comment).
int step_threads(int shards) { return shards > 1 ? shards : qm::threads(); }

struct QueryFixture {
  qm::Weights w;
  std::vector<std::uint8_t> img;
  qm::Observation obs;
  std::string source;
  QueryFixture(int patch, int keypoints, const std::string& path = "") {
    if (!path.empty() && std::filesystem::exists(path)) {
      w = qm::Weights::load(path);
      source = path;
    } else {
      qm::ModelConfig c;
      c.patch = patch;
      c.keypoints = keypoints;
      w = qm::Weights::init(c, qm::Vocabulary::build({"put the red block in the bowl"}), 5);
      source = "random weights, patch " + std::to_string(patch) + ", keypoints " +
               std::to_string(keypoints);
    }
    const int s = w.config.image_size;
    img = std::vector<std::uint8_t>(std::size_t(s) * s * 3);
    qm::Rng r(7);
    for (auto& p : img) p = std::uint8_t(r.below(256));
    obs.agentview = obs.wrist = img.data();
    obs.image_size = s;
    obs.instruction = "put the red block in the bowl";
  }
};

// A random batch for a training step of `c`.
qm::Batch<float> random_batch(const qm::ModelConfig& c, int B) {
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
  return b;
}

// ---- Google Benchmark shapes (--gbench) -------------------------------------------------

void BM_GemmPeak(benchmark::State& state) {
  const int n = static_cast<int>(state.range(0));
  auto a = random_buffer(std::size_t(n) * n, 1), b = random_buffer(std::size_t(n) * n, 2);
  qm::AlignedVector<float> c(std::size_t(n) * n);
  for (auto _ : state) {
    qm::linear_forward<float>(c.data(), a.data(), b.data(), nullptr, n, n, n);
    benchmark::DoNotOptimize(c.data());
  }
  state.counters["GFLOP/s"] =
      benchmark::Counter(2.0 * n * n * n * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
  state.counters["threads"] = qm::threads();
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
  const auto t0 = Clock::now();
  for (auto _ : state) {
    qm::query(f.w, st, f.obs, r);
    benchmark::DoNotOptimize(r.nominal.data());
  }
  const double secs = seconds_since(t0);
  const double flops = qm::query_flops(f.w.config, q);
  const double gflops = state.iterations() * flops * 1e-9 / secs;
  state.counters["ms/query"] = secs * 1e3 / double(state.iterations());
  state.counters["frac_of_peak"] = gflops / peak_at(qm::threads());
  state.counters["GFLOP/s"] =
      benchmark::Counter(flops * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
  state.counters["GFLOP/query"] = flops * 1e-9;
  state.counters["threads"] = qm::threads();
  state.SetLabel(std::string(qm::head_name(q.head)) + " patch " + std::to_string(state.range(0)) +
                 " K " + std::to_string(q.K) + " keypoints " + std::to_string(state.range(3)));
}

// One training step (forward + backward + no optimizer) on a batch; samples/s.
// Arguments: patch, batch, keypoints, shards (data parallelism, model/trainer.hpp).
void BM_TrainStep(benchmark::State& state) {
  qm::ModelConfig c;
  c.patch = static_cast<int>(state.range(0));
  c.keypoints = static_cast<int>(state.range(2));
  const int B = static_cast<int>(state.range(1));
  const auto w = qm::Weights::init(c, qm::Vocabulary::build({"a b c"}), 1);
  qm::ShardedGraph g(c, w.tensors, B, static_cast<int>(state.range(3)));
  const qm::Batch<float> b = random_batch(c, B);
  qm::AlignedVector<float> grad(w.data.size());
  const auto t0 = Clock::now();
  for (auto _ : state) {
    std::fill(grad.begin(), grad.end(), 0.0f);
    benchmark::DoNotOptimize(g.run(w.data.data(), grad.data(), b));
  }
  const double secs = seconds_since(t0);
  state.counters["samples/s"] =
      benchmark::Counter(B, benchmark::Counter::kIsIterationInvariantRate);
  // 3 × forward (model/vla.hpp), against the peak at the threads the step really runs.
  const double flops = qm::train_step_flops(c, B);
  const int used = step_threads(g.shards());
  state.counters["GFLOP/step"] = flops * 1e-9;
  state.counters["frac_of_peak"] = state.iterations() * flops * 1e-9 / secs / peak_at(used);
  state.counters["threads"] = qm::threads();
  state.counters["threads_used"] = used;
  state.counters["shards"] = g.shards();
}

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

// ---- interleaved thread scaling (default) -----------------------------------------------

struct Series {
  std::vector<double> v;
  double median() const {
    auto s = v;
    std::sort(s.begin(), s.end());
    const std::size_t n = s.size();
    return n % 2 ? s[n / 2] : 0.5 * (s[n / 2 - 1] + s[n / 2]);
  }
  double min() const { return *std::min_element(v.begin(), v.end()); }
  double max() const { return *std::max_element(v.begin(), v.end()); }
  double spread() const { return max() / min(); }
};

struct PerThreads {
  Series peak_gflops, query_ms, step_ms;
};

std::vector<int> parse_list(const std::string& s) {
  std::vector<int> out;
  std::size_t at = 0;
  while (at <= s.size()) {
    const std::size_t comma = std::min(s.find(',', at), s.size());
    out.push_back(std::stoi(s.substr(at, comma - at)));
    at = comma + 1;
  }
  return out;
}

int scaling(int blocks, int kQueries, const std::vector<int>& thread_counts,
            const std::string& model_path, const std::string& json_path) {
  constexpr int kSteps = 2, kBatch = 32;
  QueryFixture f(16, 16, model_path);
  qm::QueryConfig q;
  q.head = qm::Head::flow;
  q.K = 5;
  q.sigma = 0.25f;
  qm::InferenceState st(f.w, q, 1);
  qm::QueryResult r;
  const qm::ModelConfig& c = f.w.config;
  const auto tw = qm::Weights::init(c, f.w.vocab, 1);
  const qm::Batch<float> batch = random_batch(c, kBatch);
  qm::AlignedVector<float> grad(tw.data.size());
  std::map<int, std::unique_ptr<qm::ShardedGraph>> graphs;  // one shard per thread
  for (int n : thread_counts)
    graphs[n] = std::make_unique<qm::ShardedGraph>(c, tw.tensors, kBatch, n);
  const double query_flops = qm::query_flops(c, q), step_flops = qm::train_step_flops(c, kBatch);

  std::map<int, PerThreads> m;
  auto run_block = [&](int n, bool record) {
    qm::set_threads(n);
    // Untimed settling: OpenMP workers of the previous thread count spin for a while after
    // their last region, and on a 2-core machine that spin takes the core from this block.
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
    const double peak = gemm_gflops(4);
    qm::query(f.w, st, f.obs, r);  // after a thread switch, the first call sets up the halves
    auto t0 = Clock::now();
    for (int i = 0; i < kQueries; ++i) qm::query(f.w, st, f.obs, r);
    const double query_ms = seconds_since(t0) * 1e3 / kQueries;
    t0 = Clock::now();
    for (int i = 0; i < kSteps; ++i) {
      std::fill(grad.begin(), grad.end(), 0.0f);
      (void)graphs[n]->run(tw.data.data(), grad.data(), batch);
    }
    const double step_ms = seconds_since(t0) * 1e3 / kSteps;
    if (!record) return;
    m[n].peak_gflops.v.push_back(peak);
    m[n].query_ms.v.push_back(query_ms);
    m[n].step_ms.v.push_back(step_ms);
  };
  for (int n : thread_counts) run_block(n, false);  // warm-up
  for (int b = 0; b < blocks; ++b)
    for (int n : thread_counts) run_block(n, true);

  std::printf("bench_model: %s, build %s; model %s\n", qm::cpu_model().c_str(),
              qm::build_isa().c_str(), f.source.c_str());
  std::printf(
      "%d interleaved blocks per thread count (each: 4 GEMMs 512^3, %d queries, %d training "
      "steps)\n",
      blocks, kQueries, kSteps);
  std::printf(
      "query: flow, K %d, perturbation + sampling, %.3f GFLOP; training step: batch %d, "
      "one shard per thread, %.2f GFLOP\n",
      q.K, query_flops * 1e-9, kBatch, step_flops * 1e-9);
  std::printf("%7s %14s %14s %9s %9s %9s %14s %9s\n", "threads", "peak GFLOP/s", "query ms",
              "spread", "of peak", "step ms", "step spread", "of peak");
  nlohmann::json out;
  out["cpu"] = qm::cpu_model();
  out["build_isa"] = qm::build_isa();
  out["model"] = f.source;
  out["blocks"] = blocks;
  out["query_gflop"] = query_flops * 1e-9;
  out["step_gflop"] = step_flops * 1e-9;
  out["peak_note"] = "GEMM peak = best block (best-of), median also given";
  for (int n : thread_counts) {
    const PerThreads& p = m[n];
    const double peak = p.peak_gflops.max();
    const double qfrac = query_flops * 1e-9 / (p.query_ms.median() * 1e-3) / peak;
    const double sfrac = step_flops * 1e-9 / (p.step_ms.median() * 1e-3) / peak;
    std::printf("%7d %8.1f (%4.0f) %8.2f (%4.2f) %9.2f %8.0f %% %9.1f %14.2f %8.0f %%\n", n, peak,
                p.peak_gflops.median(), p.query_ms.median(), p.query_ms.min(), p.query_ms.spread(),
                100 * qfrac, p.step_ms.median(), p.step_ms.spread(), 100 * sfrac);
    nlohmann::json t;
    t["threads"] = n;
    t["step_threads_used"] = n;
    t["peak_gflops_best"] = peak;
    t["peak_gflops_median"] = p.peak_gflops.median();
    t["query_ms_median"] = p.query_ms.median();
    t["query_ms_min"] = p.query_ms.min();
    t["query_ms_max"] = p.query_ms.max();
    t["query_spread"] = p.query_ms.spread();
    t["query_frac_of_peak"] = qfrac;
    t["step_ms_median"] = p.step_ms.median();
    t["step_spread"] = p.step_ms.spread();
    t["step_frac_of_peak"] = sfrac;
    t["query_ms_blocks"] = p.query_ms.v;
    t["step_ms_blocks"] = p.step_ms.v;
    t["peak_gflops_blocks"] = p.peak_gflops.v;
    out["by_threads"].push_back(t);
  }
  std::printf(
      "(peak: best block, median in brackets; query: median, fastest block in brackets;"
      " spread: slowest / fastest block)\n");
  if (thread_counts.size() >= 2) {
    const int a = thread_counts[0], b = thread_counts[1];
    // Per-block speed-up (same block, adjacent in time), then its median.
    Series qs, ss;
    for (int i = 0; i < blocks; ++i) {
      qs.v.push_back(m[a].query_ms.v[i] / m[b].query_ms.v[i]);
      ss.v.push_back(m[a].step_ms.v[i] / m[b].step_ms.v[i]);
    }
    std::printf(
        "speed-up %d -> %d threads (median of per-block ratios): query %.2fx (%.2f-%.2f), "
        "training step %.2fx (%.2f-%.2f)\n",
        a, b, qs.median(), qs.min(), qs.max(), ss.median(), ss.min(), ss.max());
    out["speedup_query"] = qs.median();
    out["speedup_step"] = ss.median();
  }
  if (!json_path.empty()) {
    std::ofstream file(json_path);
    file << out.dump(2) << "\n";
    if (!file) {
      std::fprintf(stderr, "bench_model: cannot write %s\n", json_path.c_str());
      return 1;
    }
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  int blocks = 12, queries = 20;
  std::string threads = "1,2", model_path = "models/flow-kp3.qvla", json_path;
  bool gbench = false;
  std::vector<char*> rest = {argv[0]};
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    auto value = [&]() -> std::string {
      if (i + 1 >= argc) {
        std::fprintf(stderr, "bench_model: %s needs a value\n", a.c_str());
        std::exit(2);
      }
      return argv[++i];
    };
    if (a == "--help" || a == "-h") {
      std::printf(
          "bench_model: query and training-step speed, thread scaling, fraction of the GEMM "
          "peak\n"
          "  --blocks N      interleaved blocks per thread count (default 12, at least 10 for a "
          "spread)\n"
          "  --queries N     queries per block (default 20: a block of ~0.1 s, so a spread is\n"
          "                  of runs, not of one descheduled query)\n"
          "  --threads LIST  thread counts, interleaved (default 1,2)\n"
          "  --model PATH    weights for the shapes (default models/flow-kp3.qvla; random if "
          "missing)\n"
          "  --json PATH     also write the figures as JSON\n"
          "  --gbench        run the Google Benchmark shapes instead (--benchmark_* flags)\n");
      return 0;
    }
    if (a == "--blocks") {
      blocks = std::stoi(value());
    } else if (a == "--queries") {
      queries = std::stoi(value());
    } else if (a == "--threads") {
      threads = value();
    } else if (a == "--model") {
      model_path = value();
    } else if (a == "--json") {
      json_path = value();
    } else if (a == "--gbench") {
      gbench = true;
    } else if (a.rfind("--benchmark_", 0) == 0) {
      gbench = true;
      rest.push_back(argv[i]);
    } else {
      std::fprintf(stderr, "bench_model: unknown option %s (--help)\n", a.c_str());
      return 2;
    }
  }
  if (!gbench) {
    if (blocks < 1) {
      std::fprintf(stderr, "bench_model: --blocks must be >= 1\n");
      return 2;
    }
    if (queries < 1) {
      std::fprintf(stderr, "bench_model: --queries must be >= 1\n");
      return 2;
    }
    return scaling(blocks, queries, parse_list(threads), model_path, json_path);
  }
  int n = int(rest.size());
  benchmark::Initialize(&n, rest.data());
  qm::threads();  // QUALM_MODEL_THREADS (default 1)
  std::printf("GEMM peak (512^3 float, linear_forward, %d threads, best of 5): %.1f GFLOP/s\n",
              qm::threads(), peak_at(qm::threads()));
  benchmark::RunSpecifiedBenchmarks();
  benchmark::Shutdown();
  return 0;
}
