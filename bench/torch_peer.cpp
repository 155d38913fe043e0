// bench_torch_peer: the reference VLA re-implemented in LibTorch ops, reading the same
// weights files through qualm::model::Weights::load. It checks that the two agree (query
// outputs of both heads, and one training step's losses and gradients), then times one
// uncertainty query and one training step in Qualm and in LibTorch, in the same run.
//
//   build-torch/bench/bench_torch_peer [--flow models/flow.qvla] [--l1 models/l1.qvla]
//                                      [--threads 1] [--query-reps 10] [--train-reps 5]
//                                      [--json PATH]
//
// Timing: the two implementations alternate in blocks (Qualm n calls, LibTorch n calls,
// repeated `reps` times), so a change in the machine's load hits both; best and median
// per-call wall time and process CPU time are printed, with the ratio torch / qualm.
// --json writes the same figures (medians, spread = slowest / fastest block, the median of
// the per-block-pair ratios, the GEMM peaks, threads and the BLAS loaded) for scripts/bench.
// Google Benchmark runs one benchmark after the other, which on this shared machine
// would let a load change between the two runs decide the ratio; hence a plain main().
//
// LibTorch's matrix products go to whatever libblas.so.3 the alternatives system points
// to: with only libtorch-dev installed that is the reference (netlib) BLAS, many times
// slower than an optimised one. The BLAS actually loaded is printed; for a fair peer run
// it with OpenBLAS (docs/model.md, Benchmarks: LD_LIBRARY_PATH, OPENBLAS_CORETYPE).
#include "model/layers.hpp"
#include "model/rng.hpp"
#include "model/trainer.hpp"
#include "model/vla.hpp"
#include "model/weights.hpp"

#include <torch/torch.h>
#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <ctime>
#include <fstream>
#include <functional>
#include <map>
#include <optional>
#include <string>
#include <vector>

namespace qm = qualm::model;
using torch::Tensor;

namespace {

// ---- the model in LibTorch ops ---------------------------------------------------------
// Tensors are [batch, tokens, width]; parameter names and layouts are the weights file's
// (linear weights [in, out], as model/layers.hpp's linear_forward).
class TorchVla {
 public:
  TorchVla(const qm::Weights& w, bool trainable) : c_(w.config) {
    for (const auto& t : w.tensors) {
      std::vector<std::int64_t> shape(t.shape.begin(), t.shape.end());
      Tensor p = torch::from_blob(const_cast<float*>(w.tensor(t.name)), shape, torch::kFloat)
                     .clone()
                     .set_requires_grad(trainable);
      params_.emplace(t.name, p);
    }
    const int half = c_.time_dim / 2;
    std::vector<double> f(half);
    for (int i = 0; i < half; ++i)
      f[i] = std::exp(std::log(1000.0) * (half > 1 ? double(i) / (half - 1) : 0.0));
    freqs_ = torch::tensor(f, torch::kDouble);
  }

  const Tensor& p(const std::string& name) const { return params_.at(name); }
  const std::map<std::string, Tensor>& params() const { return params_; }
  const qm::ModelConfig& config() const { return c_; }

  // image U8 [S, S, 3] → patches [(S/p)², p·p·3], raster order, values in [-1, 1].
  Tensor patchify(const std::uint8_t* image) const {
    const int S = c_.image_size, pp = c_.patch, n = S / pp;
    Tensor img =
        torch::from_blob(const_cast<std::uint8_t*>(image), {n, pp, n, pp, 3}, torch::kUInt8);
    return (img.to(torch::kFloat) * float(2.0 / 255.0) - 1.0f)
        .permute({0, 2, 1, 3, 4})
        .reshape({n * n, pp * pp * 3});
  }

  // patches [B, CP, pd], words Long [B, Lw], proprio [B, 8] (normalised) → x [B, T, D].
  Tensor embed(const Tensor& patches, const Tensor& words, const Tensor& proprio) const {
    std::vector<Tensor> parts{lin(patches, "patch")};
    if (c_.keypoints > 0) parts.push_back(keypoint_tokens(patches));
    parts.push_back(torch::embedding(p("word.emb"), words));
    parts.push_back(lin(proprio, "proprio").unsqueeze(1));
    return torch::cat(parts, 1) + p("pos");
  }

  // The keypoint stem (ModelConfig::keypoints): patches [B, CP, pd] → [B, cameras, D].
  Tensor keypoint_tokens(const Tensor& patches) const {
    const std::int64_t B = patches.size(0), cams = c_.cameras, S = c_.image_size, pp = c_.patch,
                       n = S / pp, NI = B * cams;
    Tensor img = patches.reshape({NI, n, n, pp, pp, 3})
                     .permute({0, 5, 1, 3, 2, 4})  // [NI, 3, n, pp, n, pp]
                     .reshape({NI, 3, S, S});
    Tensor g = gelu(conv(img, "stem.conv1", 3, c_.stem_channels, qm::kStemConv1));
    Tensor z = conv(g, "stem.conv2", c_.stem_channels, c_.keypoints, qm::kStemConv2);
    const std::int64_t Ho = z.size(2), Wo = z.size(3);
    Tensor prob = torch::softmax(z.reshape({NI, c_.keypoints, Ho * Wo}), -1);
    auto centres = [](std::int64_t m) {
      return (torch::arange(m, torch::kFloat) * 2 + 1) / float(m) - 1;
    };
    Tensor xs = centres(Wo).repeat({Ho}), ys = centres(Ho).repeat_interleave(Wo);
    Tensor kp = torch::stack({(prob * xs).sum(-1), (prob * ys).sum(-1)}, -1)  // [NI, C, 2]
                    .reshape({B, cams, 2 * c_.keypoints});
    std::vector<Tensor> tokens;
    for (int cam = 0; cam < cams; ++cam)
      tokens.push_back(lin(kp.select(1, cam), "stem.token." + std::to_string(cam)));
    return torch::stack(tokens, 1);
  }

  // Qualm's conv weights are [k·k·Cin, Cout] over NHWC im2col rows; torch's [Cout, Cin, k, k].
  Tensor conv(const Tensor& x, const std::string& n, int cin, int cout, qm::StemConv g) const {
    Tensor w = p(n + ".w").reshape({g.k, g.k, cin, cout}).permute({3, 2, 0, 1});
    return torch::conv2d(x, w, p(n + ".b"), g.stride, g.pad);
  }

  // Pre-LN blocks, then LN_f. w2eps [B, nl, T, D] is added after fc2 in layers
  // [l0, l0 + nl) (fc2(g + eps) = fc2(g) + W2·eps, as Qualm); undefined = unperturbed.
  Tensor backbone(Tensor x, const Tensor& w2eps = {}, int l0 = 0) const {
    for (int l = 0; l < c_.layers; ++l) {
      const std::string b = "backbone." + std::to_string(l);
      auto qkv = lin(ln(x, b + ".ln1"), b + ".attn.qkv").chunk(3, -1);
      Tensor x1 = x + lin(attention(qkv[0], qkv[1], qkv[2]), b + ".attn.proj");
      Tensor m = lin(gelu(lin(ln(x1, b + ".ln2"), b + ".mlp.fc1")), b + ".mlp.fc2");
      if (w2eps.defined() && l >= l0 && l < l0 + w2eps.size(1)) m = m + w2eps.select(1, l - l0);
      x = m + x1;
    }
    return ln(x, "backbone.ln_f");
  }

  // Cross-attention keys/values [Bm, T, 2D] of every block of head `h` ("flow" | "l1").
  std::vector<Tensor> head_memory(const std::string& h, const Tensor& mem) const {
    std::vector<Tensor> kv;
    for (int j = 0; j < c_.head_layers; ++j)
      kv.push_back(lin(mem, h + "." + std::to_string(j) + ".ca.kv"));
    return kv;
  }

  // One head pass over Bh chunks; kv[j] [Bh, T, 2D]. Flow: xt [Bh, H, d], t [Bh] →
  // velocity [Bh, H, d]; L1 (xt, t undefined): chunk [Bh, H, d].
  Tensor head(const std::string& h, const std::vector<Tensor>& kv, const Tensor& xt,
              const Tensor& t) const {
    const std::int64_t Bh = kv[0].size(0);
    Tensor z;
    if (h == "flow") {
      Tensor arg = t.to(torch::kDouble).unsqueeze(1) * freqs_.unsqueeze(0);
      Tensor feat = torch::cat({arg.sin(), arg.cos()}, 1).to(torch::kFloat);  // [Bh, Dt]
      Tensor temb = gelu(lin(feat, "flow.time"));                             // [Bh, D]
      z = lin(xt, "flow.action_in") + temb.unsqueeze(1) + p("flow.pos");
    } else {
      z = p("l1.queries").unsqueeze(0).expand({Bh, c_.horizon, c_.width});
    }
    for (int j = 0; j < c_.head_layers; ++j) {
      const std::string b = h + "." + std::to_string(j);
      auto qkv = lin(ln(z, b + ".ln1"), b + ".sa.qkv").chunk(3, -1);
      Tensor z1 = z + lin(attention(qkv[0], qkv[1], qkv[2]), b + ".sa.proj");
      Tensor q = lin(ln(z1, b + ".ln2"), b + ".ca.q");
      auto k_v = kv[j].chunk(2, -1);
      Tensor z2 = z1 + lin(attention(q, k_v[0], k_v[1]), b + ".ca.proj");
      z = z2 + lin(gelu(lin(ln(z2, b + ".ln3"), b + ".mlp.fc1")), b + ".mlp.fc2");
    }
    return lin(ln(z, h + ".ln_f"), h + ".out");
  }

 private:
  Tensor lin(const Tensor& x, const std::string& n) const {
    auto sizes = x.sizes().vec();
    Tensor y = torch::addmm(p(n + ".b"), x.reshape({-1, sizes.back()}), p(n + ".w"));
    sizes.back() = y.size(1);
    return y.view(sizes);
  }
  Tensor ln(const Tensor& x, const std::string& n) const {
    return torch::layer_norm(x, {c_.width}, p(n + ".g"), p(n + ".b"), 1e-5);
  }
  static Tensor gelu(const Tensor& x) { return torch::gelu(x, "tanh"); }
  // Multi-head scaled dot-product attention, no mask: q [B, Tq, D], k and v [B, Tk, D].
  Tensor attention(const Tensor& q, const Tensor& k, const Tensor& v) const {
    const std::int64_t B = q.size(0), Tq = q.size(1), D = c_.width, NH = c_.heads, hd = D / NH;
    auto split = [&](const Tensor& x) { return x.reshape({B, x.size(1), NH, hd}).transpose(1, 2); };
    Tensor s = torch::matmul(split(q), split(k).transpose(-2, -1)) * (1.0f / std::sqrt(float(hd)));
    return torch::matmul(torch::softmax(s, -1), split(v)).transpose(1, 2).reshape({B, Tq, D});
  }

  qm::ModelConfig c_;
  std::map<std::string, Tensor> params_;
  Tensor freqs_;  // F64 [time_dim / 2], as qualm::model::time_features
};

// The uncertainty query in LibTorch, batched as Qualm batches it: backbone for 1 + K
// sequences (nominal + perturbed), the head for 1 + 2K chunks (flow: nominal, perturbed,
// sampled; the sampled chunks attend to the nominal memory) or 1 + K (L1).
struct TorchQuery {
  const TorchVla& m;
  const qm::Vocabulary* vocab;  // tokenisation is not the model: Qualm's, for both
  bool flow;
  int K;
  Tensor w2eps;     // [1 + K, nl, T, D], row 0 zero (nominal)
  Tensor kv_index;  // Long [Bh]: memory sequence of each chunk

  // eps(k, l): the episode's site noise F32 [T, F] (InferenceState::site_noise).
  TorchQuery(const TorchVla& model, const qm::Vocabulary& words, bool flow_head, int k,
             const std::function<const float*(int, int)>& eps)
      : m(model), vocab(&words), flow(flow_head), K(k) {
    const qm::ModelConfig& c = m.config();
    std::vector<Tensor> rows{torch::zeros({c.layers, c.tokens(), c.width})};
    for (int s = 0; s < K; ++s) {
      std::vector<Tensor> layers;
      for (int l = 0; l < c.layers; ++l) {
        Tensor e = torch::from_blob(const_cast<float*>(eps(s, l)), {c.tokens(), c.mlp});
        layers.push_back(torch::matmul(e, m.p("backbone." + std::to_string(l) + ".mlp.fc2.w")));
      }
      rows.push_back(torch::stack(layers));
    }
    w2eps = torch::stack(rows).detach();
    const int Bh = flow ? 1 + 2 * K : 1 + K;
    std::vector<std::int64_t> idx(Bh);
    for (int j = 0; j < Bh; ++j) idx[j] = j <= K ? j : 0;
    kv_index = torch::tensor(idx, torch::kLong);
  }

  // x_start [Bh, H, d] (flow; ignored for L1) → final chunks [Bh, H, d].
  Tensor run(const qm::Observation& obs, const Tensor& x_start) const {
    const qm::ModelConfig& c = m.config();
    Tensor patches = torch::cat({m.patchify(obs.agentview), m.patchify(obs.wrist)}).unsqueeze(0);
    std::vector<std::int64_t> ids;
    for (auto id : vocab->encode(obs.instruction, c.max_words)) ids.push_back(id);
    Tensor words = torch::tensor(ids, torch::kLong).unsqueeze(0);
    Tensor raw = torch::tensor(std::vector<float>(obs.proprio.begin(), obs.proprio.end()));
    Tensor mean = torch::tensor(std::vector<float>(c.proprio_mean.begin(), c.proprio_mean.end()));
    Tensor stdv = torch::tensor(std::vector<float>(c.proprio_std.begin(), c.proprio_std.end()));
    Tensor proprio = ((raw - mean) / stdv).unsqueeze(0);

    Tensor x = m.embed(patches, words, proprio).expand({1 + K, c.tokens(), c.width});
    Tensor mem = m.backbone(x, w2eps, 0);
    std::vector<Tensor> kv = m.head_memory(flow ? "flow" : "l1", mem);
    for (auto& t : kv) t = t.index_select(0, kv_index);
    if (!flow) return m.head("l1", kv, {}, {});
    Tensor xs = x_start.clone();
    const float dt = 1.0f / float(c.flow_steps);
    for (int st = 0; st < c.flow_steps; ++st) {
      Tensor t = torch::full({xs.size(0)}, float(st) * dt);
      xs = xs + dt * m.head("flow", kv, xs, t);
    }
    return xs;
  }
};

// Qualm's random streams (model/vla.hpp): the perturbation noise from the eps stream,
// and per query the flow start noise: x0 for the nominal and perturbed chunks from the
// start stream, K more for the sampled ones from the sampled stream. Returns
// [1 + 2K, H, d] for query number `step` (0-based) of the episode.
Tensor qualm_start_noise(const qm::ModelConfig& c, const qm::QueryConfig& q, std::uint64_t seed,
                         int step, std::vector<float>* eps_out = nullptr) {
  qm::Rng eps_rng(qm::Rng::mix(seed, 1)), start_rng(qm::Rng::mix(seed, 2)),
      sampled_rng(qm::Rng::mix(seed, 3));
  const std::size_t n_eps = std::size_t(q.K) * c.layers * c.tokens() * c.mlp;
  for (std::size_t i = 0; i < n_eps; ++i) {
    const float e = float(q.sigma * eps_rng.normal());
    if (eps_out) eps_out->push_back(e);
  }
  const int Hd = c.horizon * c.action_dim;
  std::vector<float> x(std::size_t(1 + 2 * q.K) * Hd);
  for (int s = 0; s <= step; ++s) {
    for (int i = 0; i < Hd; ++i) x[i] = float(start_rng.normal());
    for (int j = 1; j <= q.K; ++j) std::copy(x.begin(), x.begin() + Hd, x.begin() + j * Hd);
    for (std::size_t i = std::size_t(1 + q.K) * Hd; i < x.size(); ++i)
      x[i] = float(sampled_rng.normal());
  }
  return torch::tensor(x).view({1 + 2 * q.K, c.horizon, c.action_dim});
}

double max_abs_diff(const float* a, const Tensor& b) {
  Tensor bc = b.detach().contiguous();
  const float* p = bc.data_ptr<float>();
  double m = 0;
  for (std::int64_t i = 0; i < bc.numel(); ++i) m = std::max(m, std::abs(double(a[i]) - p[i]));
  return m;
}

// A deterministic synthetic camera image: a shaded table, two coloured blocks, a little
// seeded noise (the exact content does not matter for agreement or speed).
std::vector<std::uint8_t> synthetic_image(int S, std::uint64_t seed) {
  qm::Rng r(seed);
  std::vector<std::uint8_t> img(std::size_t(S) * S * 3);
  const int bx = 10 + int(r.below(30)), by = 20 + int(r.below(30));
  for (int y = 0; y < S; ++y)
    for (int x = 0; x < S; ++x) {
      int rgb[3] = {120 + y, 100 + y / 2, 80 + x / 3};
      if (x >= bx && x < bx + 10 && y >= by && y < by + 10) rgb[0] = 220, rgb[1] = 30, rgb[2] = 30;
      if (x >= 40 && x < 52 && y >= 8 && y < 18) rgb[0] = 30, rgb[1] = 60, rgb[2] = 210;
      for (int k = 0; k < 3; ++k)
        img[(std::size_t(y) * S + x) * 3 + k] =
            std::uint8_t(std::clamp(rgb[k] + int(r.below(9)) - 4, 0, 255));
    }
  return img;
}

// ---- timing ------------------------------------------------------------------------------
double wall_now() {
  timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return ts.tv_sec + ts.tv_nsec * 1e-9;
}
double cpu_now() {
  timespec ts;
  clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &ts);
  return ts.tv_sec + ts.tv_nsec * 1e-9;
}

struct Timing {
  std::vector<double> wall, cpu;  // ms per call, one entry per block
  double best() const { return *std::min_element(wall.begin(), wall.end()); }
  double median() const {
    auto v = wall;
    std::sort(v.begin(), v.end());
    return v[v.size() / 2];
  }
  double best_cpu() const { return *std::min_element(cpu.begin(), cpu.end()); }
  double spread() const { return *std::max_element(wall.begin(), wall.end()) / best(); }
};

// The median over blocks of torch / qualm, each pair measured back to back.
double pair_ratio(const Timing& q, const Timing& t) {
  std::vector<double> r;
  for (std::size_t i = 0; i < q.wall.size() && i < t.wall.size(); ++i)
    r.push_back(t.wall[i] / q.wall[i]);
  std::sort(r.begin(), r.end());
  return r.empty() ? 0 : r[r.size() / 2];
}

nlohmann::json timing_json(const Timing& q, const Timing& t, double flops) {
  return {{"qualm_ms_median", q.median()},
          {"qualm_ms_best", q.best()},
          {"qualm_spread", q.spread()},
          {"torch_ms_median", t.median()},
          {"torch_ms_best", t.best()},
          {"torch_spread", t.spread()},
          {"ratio_median", t.median() / q.median()},
          {"ratio_best", t.best() / q.best()},
          {"ratio_pairs_median", pair_ratio(q, t)},
          {"blocks", q.wall.size()},
          {"gflop", flops * 1e-9}};
}

// reps blocks of n calls each, alternating a (Qualm) and b (LibTorch).
void interleave(const std::function<void()>& a, const std::function<void()>& b, int reps, int n,
                Timing& ta, Timing& tb) {
  a();  // warm-up: first-call allocations, lazy initialisation
  b();
  for (int r = 0; r < reps; ++r)
    for (auto [f, t] : {std::pair{&a, &ta}, std::pair{&b, &tb}}) {
      const double w0 = wall_now(), c0 = cpu_now();
      for (int i = 0; i < n; ++i) (*f)();
      t->wall.push_back((wall_now() - w0) * 1e3 / n);
      t->cpu.push_back((cpu_now() - c0) * 1e3 / n);
    }
}

// goal: the ratio the query must reach (docs/bench.md: 2.5x on one thread, 3x on two), or 0
// for none (the training step's goal is a fraction of the GEMM peak, not a ratio).
void report(const char* what, const Timing& q, const Timing& t, int reps, int n, double goal) {
  std::printf("%s (%d blocks x %d calls, alternating):\n", what, reps, n);
  std::printf("  qualm : best %8.2f ms  median %8.2f ms  (cpu best %8.2f ms)\n", q.best(),
              q.median(), q.best_cpu());
  std::printf("  torch : best %8.2f ms  median %8.2f ms  (cpu best %8.2f ms)\n", t.best(),
              t.median(), t.best_cpu());
  std::printf("  ratio torch/qualm: best %.2fx  median %.2fx  cpu %.2fx", t.best() / q.best(),
              t.median() / q.median(), t.best_cpu() / q.best_cpu());
  if (goal > 0)
    std::printf("  -> median %s (>= %.1fx)", t.median() / q.median() >= goal ? "MEETS" : "BELOW",
                goal);
  std::printf("\n");
}

// Best GFLOP/s of a 512^3 float GEMM: Qualm's linear layer (the kernel of model/gemm.hpp),
// and torch::mm (the BLAS LibTorch loads).
struct GemmPeak {
  double qualm = 0, torch = 0;
  double best() const { return std::max(qualm, torch); }
};

GemmPeak gemm_peak() {
  const int n = 512;
  const double flops = 2.0 * n * n * n;
  qm::AlignedVector<float> a(std::size_t(n) * n), b(a.size()), c(a.size());
  qm::Rng r(5);
  for (auto& x : a) x = float(r.normal());
  for (auto& x : b) x = float(r.normal());
  const Tensor ta = torch::randn({n, n}), tb = torch::randn({n, n});
  GemmPeak peak;
  for (int rep = 0; rep < 6; ++rep) {
    double t0 = wall_now();
    for (int i = 0; i < 4; ++i)
      qm::linear_forward<float>(c.data(), a.data(), b.data(), nullptr, n, n, n);
    peak.qualm = std::max(peak.qualm, 4 * flops / (wall_now() - t0) * 1e-9);
    t0 = wall_now();
    for (int i = 0; i < 4; ++i) (void)torch::mm(ta, tb).data_ptr<float>();
    peak.torch = std::max(peak.torch, 4 * flops / (wall_now() - t0) * 1e-9);
  }
  return peak;
}

// How far from the machine's limit the ratio is: at the better GEMM peak the work would
// take flops / peak, so no implementation could beat this torch by more than
// torch_best / (flops / peak).
void report_bound(double flops, const GemmPeak& peak, const Timing& q, const Timing& t) {
  const double floor_ms = flops / (peak.best() * 1e9) * 1e3;
  std::printf(
      "  work %.3f GFLOP: qualm %.1f GFLOP/s (%.0f %% of the GEMM peak), torch %.1f GFLOP/s; "
      "at the peak %.2f ms, so the largest ratio any implementation could reach is %.2fx\n",
      flops * 1e-9, flops / q.best() * 1e-6, 100 * flops / q.best() * 1e-6 / peak.best(),
      flops / t.best() * 1e-6, floor_ms, t.best() / floor_ms);
}

std::string loaded_blas() {
  std::ifstream maps("/proc/self/maps");
  std::string line;
  while (std::getline(maps, line)) {
    const auto pos = line.find('/');
    if (pos != std::string::npos && line.find("blas", pos) != std::string::npos)
      return line.substr(pos);
  }
  return "(none mapped)";
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"Qualm's reference VLA against the same model in LibTorch"};
  std::string flow_path = "models/flow.qvla", l1_path = "models/l1.qvla";
  int nthreads = 1, query_reps = 10, train_reps = 5;
  bool inference_mode = false;
  std::string json_path;
  app.add_option("--json", json_path, "also write the timings as JSON to this file");
  app.add_option("--flow", flow_path, "flow-head weights");
  app.add_option("--l1", l1_path, "L1-head weights");
  app.add_option("--threads", nthreads, "threads for both (Qualm set_threads, torch)");
  app.add_option("--query-reps", query_reps, "alternating blocks of 5 queries each");
  app.add_option("--train-reps", train_reps, "alternating blocks of 2 training steps each");
  app.add_flag("--inference-mode", inference_mode,
               "torch queries under c10::InferenceMode instead of NoGradGuard");
  CLI11_PARSE(app, argc, argv);

  qm::set_threads(nthreads);
  torch::set_num_threads(nthreads);
  at::set_num_interop_threads(1);
  std::printf("threads: qualm %d, torch %d (intra-op), torch %s\n", qm::threads(),
              torch::get_num_threads(), TORCH_VERSION);
  std::printf("libblas in use by torch: %s\n", loaded_blas().c_str());

  const qm::Weights flow_w = qm::Weights::load(flow_path);
  const qm::Weights l1_w = qm::Weights::load(l1_path);
  const qm::ModelConfig& c = flow_w.config;
  const int Hd = c.horizon * c.action_dim;
  bool pass = true;
  auto verdict = [&](const char* what, double diff, double tol) {
    const bool ok = diff <= tol;
    pass = pass && ok;
    std::printf("  %-34s max |diff| %.3g  %s (<= %.0e)\n", what, diff, ok ? "PASS" : "FAIL", tol);
  };

  // ---- the same observation through both -----------------------------------------------
  const auto agent = synthetic_image(c.image_size, 11), wrist = synthetic_image(c.image_size, 12);
  qm::Observation obs;
  obs.agentview = agent.data();
  obs.wrist = wrist.data();
  obs.image_size = c.image_size;
  for (int i = 0; i < 8; ++i)
    obs.proprio[i] = c.proprio_mean[i] + 0.3f * (i % 3 - 1) * c.proprio_std[i];
  obs.instruction = "put the red block in the bowl";

  const TorchVla t_flow(flow_w, false), t_l1(l1_w, false);
  qm::QueryConfig qf;  // flow, K 5, sigma 0.25, all layers, sampling
  qm::QueryConfig ql = qf;
  ql.head = qm::Head::l1;
  const std::uint64_t seed = 20261214;
  qm::InferenceState st_flow(flow_w, qf, seed), st_l1(l1_w, ql, seed);
  qm::QueryResult r_flow, r_l1;

  std::printf("\ncorrectness (%s, %s; K %d, sigma %.2f, %d Euler steps):\n", flow_path.c_str(),
              l1_path.c_str(), qf.K, qf.sigma, c.flow_steps);
  {
    torch::NoGradGuard no_grad;
    // The eps Qualm drew must be the stream we reproduce for x0.
    std::vector<float> eps;
    const Tensor x0 = qualm_start_noise(c, qf, seed, 0, &eps);
    double eps_diff = 0;
    for (int k = 0; k < qf.K; ++k)
      for (int l = 0; l < c.layers; ++l) {
        const float* e = st_flow.site_noise(k, l);
        const float* m = eps.data() + (std::size_t(k) * c.layers + l) * c.tokens() * c.mlp;
        for (int i = 0; i < c.tokens() * c.mlp; ++i)
          eps_diff = std::max(eps_diff, double(std::abs(e[i] - m[i])));
      }
    verdict("site noise stream reproduced", eps_diff, 0);

    TorchQuery tq_flow(t_flow, flow_w.vocab, true, qf.K,
                       [&](int k, int l) { return st_flow.site_noise(k, l); });
    qm::query(flow_w, st_flow, obs, r_flow);
    const Tensor y = tq_flow.run(obs, x0);
    verdict("flow nominal chunk", max_abs_diff(r_flow.nominal.data(), y[0]), 1e-4);
    verdict("flow perturbed chunks (K)",
            max_abs_diff(r_flow.perturbed.data(), y.slice(0, 1, 1 + qf.K)), 1e-4);
    verdict("flow sampled chunks (K)", max_abs_diff(r_flow.sampled.data(), y.slice(0, 1 + qf.K)),
            1e-4);
    double spread = 0;
    for (int i = 0; i < qf.K * Hd; ++i)
      spread = std::max(spread, double(std::abs(r_flow.perturbed[i] - r_flow.nominal[i % Hd])));
    std::printf("  (for scale: perturbed - nominal up to %.3g, |nominal| up to %.3g)\n", spread,
                y[0].abs().max().item<float>());

    TorchQuery tq_l1(t_l1, l1_w.vocab, false, ql.K,
                     [&](int k, int l) { return st_l1.site_noise(k, l); });
    qm::query(l1_w, st_l1, obs, r_l1);
    const Tensor z = tq_l1.run(obs, {});
    verdict("l1 nominal chunk", max_abs_diff(r_l1.nominal.data(), z[0]), 1e-4);
    verdict("l1 perturbed chunks (K)", max_abs_diff(r_l1.perturbed.data(), z.slice(0, 1)), 1e-4);
  }

  // ---- a training batch through both (joint model: flow.qvla + l1.qvla's head) -----------
  qm::ModelConfig jc = c;
  jc.flow_head = jc.l1_head = true;
  qm::Weights joint = qm::Weights::init(jc, flow_w.vocab, 1);
  for (const auto& t : joint.tensors) {
    const qm::Weights& src = t.name.rfind("l1.", 0) == 0 ? l1_w : flow_w;
    std::memcpy(joint.tensor(t.name), src.tensor(t.name), sizeof(float) * t.size());
  }
  const int B = 32, CP = jc.cameras * jc.patches_per_camera(), pd = jc.patch_dim();
  qm::Batch<float> batch;
  batch.B = B;
  {
    qm::Rng r(99);
    batch.patches.resize(std::size_t(B) * CP * pd);
    for (int b = 0; b < B; ++b)
      for (int cam = 0; cam < jc.cameras; ++cam) {
        const auto img = synthetic_image(jc.image_size, 1000 + 2 * b + cam);
        qm::patchify(
            batch.patches.data() + (std::size_t(b) * CP + cam * jc.patches_per_camera()) * pd,
            img.data(), jc.image_size, jc.image_size, jc.patch);
      }
    batch.words.resize(std::size_t(B) * jc.max_words);
    for (int b = 0; b < B; ++b)
      for (int i = 0; i < jc.max_words; ++i)
        batch.words[std::size_t(b) * jc.max_words + i] =
            i < 6 + b % 5 ? std::int32_t(r.below(joint.vocab.size())) : qm::Vocabulary::kPad;
    auto fill = [&](qm::AlignedVector<float>& v, std::size_t n, double scale) {
      v.resize(n);
      for (auto& x : v) x = float(r.normal() * scale);
    };
    fill(batch.proprio, std::size_t(B) * 8, 1.0);
    fill(batch.actions, std::size_t(B) * Hd, 0.5);
    fill(batch.noise, std::size_t(B) * Hd, 1.0);
    batch.time.resize(B);
    for (auto& t : batch.time) t = float(r.uniform());
  }
  // Each side's training step at its best for the thread count: torch splits each op over
  // its intra-op threads, Qualm splits the batch (one shard per thread, as `qualm train
  // --shards`); with one thread both are a plain graph.
  qm::ShardedGraph graph(jc, joint.tensors, B, nthreads);
  qm::AlignedVector<float> grads(joint.data.size());
  const TorchVla t_joint(joint, true);
  const Tensor b_patches = torch::from_blob(batch.patches.data(), {B, CP, pd}, torch::kFloat);
  const Tensor b_words =
      torch::from_blob(batch.words.data(), {B, jc.max_words}, torch::kInt).to(torch::kLong);
  const Tensor b_proprio = torch::from_blob(batch.proprio.data(), {B, 8}, torch::kFloat);
  const Tensor b_actions =
      torch::from_blob(batch.actions.data(), {B, jc.horizon, jc.action_dim}, torch::kFloat);
  const Tensor b_noise =
      torch::from_blob(batch.noise.data(), {B, jc.horizon, jc.action_dim}, torch::kFloat);
  const Tensor b_time = torch::from_blob(batch.time.data(), {B}, torch::kFloat);

  auto qualm_step = [&]() {
    std::fill(grads.begin(), grads.end(), 0.0f);
    return graph.run(joint.data.data(), grads.data(), batch);
  };
  Tensor t_flow_loss, t_l1_loss;
  auto torch_step = [&]() {
    for (auto& [name, p] : t_joint.params())
      if (p.grad().defined()) p.mutable_grad().zero_();
    const Tensor mem = t_joint.backbone(t_joint.embed(b_patches, b_words, b_proprio));
    // Rectified flow: x_t = (1 − t)·x0 + t·a, target velocity a − x0.
    const Tensor tt = b_time.view({B, 1, 1});
    const Tensor xt = (1.0f - tt) * b_noise + tt * b_actions;
    const Tensor v = t_joint.head("flow", t_joint.head_memory("flow", mem), xt, b_time);
    t_flow_loss = (v - (b_actions - b_noise)).pow(2).mean();
    const Tensor y = t_joint.head("l1", t_joint.head_memory("l1", mem), {}, {});
    t_l1_loss = (y - b_actions).abs().mean();
    (t_flow_loss + t_l1_loss).backward();
  };
  {
    const qm::Losses L = qualm_step();
    torch_step();
    std::printf(
        "\ntraining step (batch %d, flow + L1 loss, weights of both files; qualm %d "
        "shard(s)):\n",
        B, graph.shards());
    std::printf("  losses: qualm flow %.6f l1 %.6f | torch flow %.6f l1 %.6f\n", L.flow, L.l1,
                t_flow_loss.item<double>(), t_l1_loss.item<double>());
    verdict("flow loss", std::abs(L.flow - t_flow_loss.item<double>()), 1e-4);
    verdict("l1 loss", std::abs(L.l1 - t_l1_loss.item<double>()), 1e-4);
    double gdiff = 0, gmax = 0;
    std::string worst;
    for (const auto& t : joint.tensors) {
      const Tensor& g = t_joint.p(t.name).grad();
      // Tensors off the loss's path (the waypoint head: this batch has no waypoints) have
      // no torch gradient; Qualm's must then be zero.
      const double d = g.defined()
                           ? max_abs_diff(grads.data() + t.offset, g)
                           : max_abs_diff(grads.data() + t.offset, torch::zeros({t.size()}));
      if (g.defined()) gmax = std::max(gmax, double(g.abs().max().item<float>()));
      if (d > gdiff) gdiff = d, worst = t.name;
    }
    std::printf("  gradients: largest |g| %.3g; worst tensor %s\n", gmax, worst.c_str());
    verdict("gradient, every tensor", gdiff, 1e-4);
  }

  // ---- speed ----------------------------------------------------------------------------
  std::printf("\nspeed (threads %d):\n", nthreads);
  const GemmPeak peak = gemm_peak();
  nlohmann::json json;
  json["threads"] = nthreads;
  json["torch_version"] = TORCH_VERSION;
  json["blas"] = loaded_blas();
  json["gemm_peak_gflops"] = {{"qualm", peak.qualm}, {"torch", peak.torch}};
  json["flow"] = flow_path;
  std::printf(
      "GEMM peak, 512^3 float: qualm (linear_forward) %.1f GFLOP/s, torch::mm %.1f GFLOP/s\n",
      peak.qualm, peak.torch);
  {
    // Fresh states so the episode streams start where the torch side's start noise does.
    qm::InferenceState st(flow_w, qf, seed);
    TorchQuery tq(t_flow, flow_w.vocab, true, qf.K,
                  [&](int k, int l) { return st.site_noise(k, l); });
    qm::Rng noise_rng(seed + 1);
    std::vector<float> x0(std::size_t(1 + 2 * qf.K) * Hd);
    Timing tqualm, ttorch;
    interleave([&] { qm::query(flow_w, st, obs, r_flow); },
               [&] {
                 std::optional<torch::NoGradGuard> no_grad;
                 std::optional<c10::InferenceMode> inference;
                 if (inference_mode)
                   inference.emplace();
                 else
                   no_grad.emplace();
                 // start noise drawn per query, as Qualm does
                 for (auto& v : x0) v = float(noise_rng.normal());
                 for (int j = 1; j <= qf.K; ++j)
                   std::copy(x0.begin(), x0.begin() + Hd, x0.begin() + j * Hd);
                 const Tensor y = tq.run(
                     obs, torch::from_blob(x0.data(), {1 + 2 * qf.K, c.horizon, c.action_dim}));
                 (void)y.data_ptr<float>();
               },
               query_reps, 5, tqualm, ttorch);
    report(inference_mode ? "query, flow, K 5, perturbation + sampling (torch: InferenceMode)"
                          : "query, flow, K 5, perturbation + sampling (torch: NoGradGuard)",
           tqualm, ttorch, query_reps, 5, nthreads == 1 ? 2.5 : 3.0);
    report_bound(qm::query_flops(c, qf), peak, tqualm, ttorch);
    json["query"] = timing_json(tqualm, ttorch, qm::query_flops(c, qf));
  }
  {
    Timing tqualm, ttorch;
    interleave([&] { (void)qualm_step(); }, torch_step, train_reps, 2, tqualm, ttorch);
    report("training step, batch 32, forward + backward, flow + L1", tqualm, ttorch, train_reps, 2,
           0);
    report_bound(qm::train_step_flops(jc, B), peak, tqualm, ttorch);
    json["train_step"] = timing_json(tqualm, ttorch, qm::train_step_flops(jc, B));
    json["train_step"]["qualm_shards"] = graph.shards();
  }
  std::printf("\nagreement: %s\n", pass ? "PASS" : "FAIL");
  json["agreement"] = pass;
  if (!json_path.empty()) {
    std::ofstream f(json_path);
    f << json.dump(2) << "\n";
    if (!f) {
      std::fprintf(stderr, "bench_torch_peer: cannot write %s\n", json_path.c_str());
      return 1;
    }
  }
  return pass ? 0 : 1;
}
