// Tests of qualm::model: layer and whole-model gradients against central finite
// differences (float64), the weights file's strict loader, the uncertainty query's
// randomness contract and batching, and that training overfits a tiny dataset.
//
// qualm::model is compiled for QUALM_MODEL_ARCH (native, x86-64-v2, -v3, -v4), and the
// SIMD width and fused multiply-adds Eigen's kernels use change how float sums round. So
// every tolerance here is one of: exact (counts, copies, and equalities within one build
// where both sides run the same kernels on the same values in the same order); float
// rounding, sized from the arithmetic and checked against what scripts/test-isa measured at
// v2 / v3 / v4 / native; or a training / sampling outcome, with the measured values and
// the margin they leave. Measurements were taken on an AMD EPYC (AVX-512) at all four.
#include "demos/dataset.hpp"
#include "model/layers.hpp"
#include "model/rng.hpp"
#include "model/trainer.hpp"
#include "model/vla.hpp"
#include "model/weights.hpp"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <functional>
#include <string>
#include <vector>

namespace qm = qualm::model;

namespace {

std::vector<double> randn(std::size_t n, qm::Rng& rng, double scale = 1.0) {
  std::vector<double> v(n);
  for (auto& x : v) x = scale * rng.normal();
  return v;
}

// Checks d(loss)/d(x[i]) == analytic[i] by central differences (float64): relative error
// |a − n| / max(|a| + |n|, 1e-6) ≤ rel_tol, or absolute error ≤ 1e-7.
// Float64 with h = 1e-5: truncation O(h²) ≈ 1e-10 and cancellation ≈ 1e-16 / h ≈ 1e-11
// relative to the loss, so a correct gradient agrees to ~1e-9 whatever the instruction set
// (measured: every element within the 1e-7 absolute floor at v2 / v3 / v4 / native), while a
// wrong one is off by O(1). rel_tol = 1e-4 sits far between the two.
void expect_gradient(const char* what, std::vector<double>& x, const std::vector<double>& analytic,
                     const std::function<double()>& loss, double rel_tol = 1e-4,
                     std::size_t stride = 1) {
  ASSERT_EQ(x.size(), analytic.size()) << what;
  const double h = 1e-5;
  double worst = 0;
  std::size_t worst_i = 0;
  for (std::size_t i = 0; i < x.size(); i += stride) {
    const double keep = x[i];
    x[i] = keep + h;
    const double lp = loss();
    x[i] = keep - h;
    const double lm = loss();
    x[i] = keep;
    const double num = (lp - lm) / (2 * h);
    const double abs_err = std::abs(num - analytic[i]);
    const double rel = abs_err / std::max(std::abs(num) + std::abs(analytic[i]), 1e-6);
    const double err = abs_err <= 1e-7 ? 0.0 : rel;
    if (err > worst) worst = err, worst_i = i;
    if (err > rel_tol && std::getenv("QUALM_GRAD_VERBOSE"))
      std::fprintf(stderr, "%s[%zu]: analytic %.9g numeric %.9g\n", what, i, analytic[i], num);
  }
  EXPECT_LE(worst, rel_tol) << what << ": worst relative error at element " << worst_i;
}

double dot(const std::vector<double>& a, const std::vector<double>& b) {
  double s = 0;
  for (std::size_t i = 0; i < a.size(); ++i) s += a[i] * b[i];
  return s;
}

}  // namespace

// ---- layer gradient checks (loss = <out, R> for a fixed random R) -------------------------

TEST(LayerGradient, Linear) {
  qm::Rng rng(1);
  const int N = 5, I = 4, O = 3;
  auto x = randn(N * I, rng), W = randn(I * O, rng), b = randn(O, rng), R = randn(N * O, rng);
  std::vector<double> out(N * O);
  auto loss = [&] {
    qm::linear_forward(out.data(), x.data(), W.data(), b.data(), N, I, O);
    return dot(out, R);
  };
  std::vector<double> dx(x.size()), dW(W.size()), db(b.size());
  qm::linear_backward(dx.data(), dW.data(), db.data(), R.data(), x.data(), W.data(), N, I, O);
  expect_gradient("linear dx", x, dx, loss);
  expect_gradient("linear dW", W, dW, loss);
  expect_gradient("linear db", b, db, loss);
}

TEST(LayerGradient, LayerNorm) {
  qm::Rng rng(2);
  const int N = 4, D = 6;
  auto x = randn(N * D, rng), g = randn(D, rng), be = randn(D, rng), R = randn(N * D, rng);
  std::vector<double> out(N * D), m(N), r(N);
  auto loss = [&] {
    qm::layernorm_forward(out.data(), m.data(), r.data(), x.data(), g.data(), be.data(), N, D);
    return dot(out, R);
  };
  loss();
  std::vector<double> dx(x.size()), dg(D), db(D);
  qm::layernorm_backward(dx.data(), dg.data(), db.data(), R.data(), x.data(), m.data(), r.data(),
                         g.data(), N, D);
  expect_gradient("layernorm dx", x, dx, loss);
  expect_gradient("layernorm dgamma", g, dg, loss);
  expect_gradient("layernorm dbeta", be, db, loss);
}

TEST(LayerGradient, Gelu) {
  qm::Rng rng(3);
  auto x = randn(50, rng, 2.0), R = randn(50, rng);
  std::vector<double> out(50);
  auto loss = [&] {
    qm::gelu_forward(out.data(), x.data(), 50);
    return dot(out, R);
  };
  std::vector<double> dx(50);
  qm::gelu_backward(dx.data(), x.data(), R.data(), 50);
  expect_gradient("gelu", x, dx, loss);
}

TEST(LayerGradient, SelfAttention) {
  qm::Rng rng(4);
  const int B = 2, Tn = 5, D = 8, NH = 2;
  auto qkv = randn(B * Tn * 3 * D, rng), R = randn(B * Tn * D, rng);
  std::vector<double> out(B * Tn * D), att(B * NH * Tn * Tn);
  qm::AttentionShape s{B, Tn, Tn, D, NH, 3 * D, 3 * D, 3 * D, nullptr};
  auto loss = [&] {
    qm::attention_forward(out.data(), att.data(), qkv.data(), qkv.data() + D, qkv.data() + 2 * D,
                          s);
    return dot(out, R);
  };
  loss();
  std::vector<double> d(qkv.size());
  qm::attention_backward(d.data(), d.data() + D, d.data() + 2 * D, R.data(), att.data(), qkv.data(),
                         qkv.data() + D, qkv.data() + 2 * D, s);
  expect_gradient("self-attention dqkv", qkv, d, loss);
}

TEST(LayerGradient, CrossAttentionWithSharedMemory) {
  qm::Rng rng(5);
  // 3 query sequences; sequences 0 and 2 attend to memory 0, sequence 1 to memory 1.
  const int B = 3, Tq = 3, Tk = 4, D = 6, NH = 3, Bm = 2;
  const int kv_map[3] = {0, 1, 0};
  auto q = randn(B * Tq * D, rng), kv = randn(Bm * Tk * 2 * D, rng), R = randn(B * Tq * D, rng);
  std::vector<double> out(B * Tq * D), att(B * NH * Tq * Tk);
  qm::AttentionShape s{B, Tq, Tk, D, NH, D, 2 * D, 2 * D, kv_map};
  auto loss = [&] {
    qm::attention_forward(out.data(), att.data(), q.data(), kv.data(), kv.data() + D, s);
    return dot(out, R);
  };
  loss();
  std::vector<double> dq(q.size()), dkv(kv.size());
  qm::attention_backward(dq.data(), dkv.data(), dkv.data() + D, R.data(), att.data(), q.data(),
                         kv.data(), kv.data() + D, s);
  expect_gradient("cross-attention dq", q, dq, loss);
  expect_gradient("cross-attention dkv", kv, dkv, loss);
}

TEST(LayerGradient, EmbeddingPositionsPatch) {
  qm::Rng rng(6);
  const int V = 5, D = 4, N = 6;
  const std::int32_t ids[N] = {0, 3, 3, 1, 4, 2};
  auto table = randn(V * D, rng), R = randn(N * D, rng);
  std::vector<double> out(N * D);
  auto loss = [&] {
    qm::embedding_forward(out.data(), ids, table.data(), N, D);
    return dot(out, R);
  };
  std::vector<double> dt(table.size());
  qm::embedding_backward(dt.data(), ids, R.data(), N, D);
  expect_gradient("embedding", table, dt, loss);

  const int B = 3, Tn = 2;
  auto pos = randn(Tn * D, rng), base = randn(B * Tn * D, rng);
  auto loss_pos = [&] {
    std::vector<double> x = base;
    qm::positions_forward(x.data(), pos.data(), B, Tn, D);
    return dot(x, R);
  };
  std::vector<double> dpos(pos.size());
  qm::positions_backward(dpos.data(), R.data(), B, Tn, D);
  expect_gradient("positions", pos, dpos, loss_pos);

  // patch embedding over a real patchified 8x8 image, patch 4
  std::vector<std::uint8_t> img(8 * 8 * 3);
  for (std::size_t i = 0; i < img.size(); ++i) img[i] = static_cast<std::uint8_t>(i * 37 % 256);
  std::vector<double> patches(4 * 48);
  qm::patchify(patches.data(), img.data(), 8, 8, 4);
  // The same formula in double on values in [-1, 1]: at most an ulp apart (measured equal).
  EXPECT_NEAR(patches[0], img[0] * 2.0 / 255 - 1, 1e-12);
  EXPECT_NEAR(patches[48 + 1], img[4 * 3 + 1] * 2.0 / 255 - 1, 1e-12);  // 2nd patch, pixel (0,4)
  auto W = randn(48 * D, rng), b = randn(D, rng), Rp = randn(4 * D, rng);
  std::vector<double> po(4 * D);
  auto loss_patch = [&] {
    qm::patch_embed_forward(po.data(), patches.data(), W.data(), b.data(), 4, 48, D);
    return dot(po, Rp);
  };
  std::vector<double> dW(W.size()), db(D);
  qm::patch_embed_backward(dW.data(), db.data(), Rp.data(), patches.data(), 4, 48, D);
  expect_gradient("patch embed dW", W, dW, loss_patch);
  expect_gradient("patch embed db", b, db, loss_patch);
}

TEST(LayerGradient, MlpBlock) {
  qm::Rng rng(7);
  const int N = 3, D = 4, F = 8;
  auto x = randn(N * D, rng), w1 = randn(D * F, rng), b1 = randn(F, rng), w2 = randn(F * D, rng),
       b2 = randn(D, rng), R = randn(N * D, rng);
  std::vector<double> out(N * D), h(N * F), g(N * F), scratch(N * F);
  auto loss = [&] {
    qm::mlp_forward(out.data(), h.data(), g.data(), x.data(),
                    qm::MlpParams<double>{w1.data(), b1.data(), w2.data(), b2.data()}, N, D, F);
    return dot(out, R);
  };
  loss();
  std::vector<double> dx(x.size()), dw1(w1.size()), db1(F), dw2(w2.size()), db2(D);
  qm::mlp_backward(dx.data(), qm::MlpGrads<double>{dw1.data(), db1.data(), dw2.data(), db2.data()},
                   R.data(), x.data(), h.data(), g.data(),
                   qm::MlpParams<double>{w1.data(), b1.data(), w2.data(), b2.data()},
                   scratch.data(), N, D, F);
  expect_gradient("mlp dx", x, dx, loss);
  expect_gradient("mlp dw1", w1, dw1, loss);
  expect_gradient("mlp db1", b1, db1, loss);
  expect_gradient("mlp dw2", w2, dw2, loss);
  expect_gradient("mlp db2", b2, db2, loss);
}

TEST(LayerGradient, Conv2dStrideAndPadding) {
  qm::Rng rng(8);
  const qm::ConvShape s{2, 6, 5, 2, 3, 3, 2, 1};  // N, H, W, Cin, Cout, k, stride, pad
  ASSERT_EQ(s.Ho(), 3);
  ASSERT_EQ(s.Wo(), 3);
  auto x = randn(std::size_t(s.N) * s.H * s.W * s.Cin, rng), W = randn(s.patch() * s.Cout, rng),
       b = randn(s.Cout, rng), R = randn(std::size_t(s.rows()) * s.Cout, rng);
  std::vector<double> out(R.size()), col(std::size_t(s.rows()) * s.patch()), dcol(col.size());
  auto loss = [&] {
    qm::conv2d_forward(out.data(), col.data(), x.data(), W.data(), b.data(), s);
    return dot(out, R);
  };
  loss();
  // The forward against the convolution's definition, with zero padding. Float64 sums of
  // k²·Cin = 18 products of O(1) terms, in another order than the im2col GEMM: ~18 × 1e-16
  // (measured ≤ 1.8e-15 at every level); 1e-12 leaves 500×.
  for (int n = 0; n < s.N; ++n)
    for (int oy = 0; oy < s.Ho(); ++oy)
      for (int ox = 0; ox < s.Wo(); ++ox)
        for (int co = 0; co < s.Cout; ++co) {
          double want = b[co];
          for (int ky = 0; ky < s.k; ++ky)
            for (int kx = 0; kx < s.k; ++kx)
              for (int ci = 0; ci < s.Cin; ++ci) {
                const int y = oy * s.stride - s.pad + ky, xx = ox * s.stride - s.pad + kx;
                if (y < 0 || y >= s.H || xx < 0 || xx >= s.W) continue;
                want += x[((std::size_t(n) * s.H + y) * s.W + xx) * s.Cin + ci] *
                        W[std::size_t((ky * s.k + kx) * s.Cin + ci) * s.Cout + co];
              }
          EXPECT_NEAR(out[((std::size_t(n) * s.Ho() + oy) * s.Wo() + ox) * s.Cout + co], want,
                      1e-12);
        }
  std::vector<double> dx(x.size()), dW(W.size()), db(b.size());
  qm::conv2d_backward(dx.data(), dW.data(), db.data(), dcol.data(), R.data(), col.data(), W.data(),
                      s);
  expect_gradient("conv dx", x, dx, loss);
  expect_gradient("conv dW", W, dW, loss);
  expect_gradient("conv db", b, db, loss);
}

TEST(LayerGradient, SpatialSoftmax) {
  qm::Rng rng(9);
  const int N = 2, H = 4, W = 5, C = 3;
  auto z = randn(std::size_t(N) * H * W * C, rng), R = randn(std::size_t(N) * 2 * C, rng);
  std::vector<double> out(R.size()), prob(z.size());
  auto loss = [&] {
    qm::spatial_softmax_forward(out.data(), prob.data(), z.data(), N, H, W, C);
    return dot(out, R);
  };
  loss();
  std::vector<double> dz(z.size());
  qm::spatial_softmax_backward(dz.data(), R.data(), prob.data(), N, H, W, C);
  expect_gradient("spatial softmax", z, dz, loss);

  // A single sharp peak at pixel (x 3, y 1) of channel 1 puts that keypoint on the
  // pixel's centre: x = (2·3 + 1)/5 − 1, y = (2·1 + 1)/4 − 1. Exact but for the other
  // pixels' weight e^-50 ≈ 2e-22 and double rounding (measured ≤ 1.1e-16 at every level).
  std::vector<double> peak(std::size_t(H) * W * C, 0.0);
  peak[(std::size_t(1) * W + 3) * C + 1] = 50;
  qm::spatial_softmax_forward(out.data(), prob.data(), peak.data(), 1, H, W, C);
  EXPECT_NEAR(out[2], 0.4, 1e-12);
  EXPECT_NEAR(out[3], -0.25, 1e-12);
  // A flat channel averages symmetric coordinates to the image centre (measured ≤ 3.2e-17).
  EXPECT_NEAR(out[0], 0.0, 1e-12);
  EXPECT_NEAR(out[1], 0.0, 1e-12);
}

// ---- fixtures for whole-model tests -------------------------------------------------------

namespace {

qm::ModelConfig tiny_config() {
  qm::ModelConfig c;
  c.image_size = 16;
  c.patch = 8;  // 4 patches per camera
  c.width = 8;
  c.layers = 2;
  c.heads = 2;
  c.mlp = 16;
  c.max_words = 4;
  c.horizon = 3;
  c.head_layers = 1;
  c.head_mlp = 8;
  c.time_dim = 4;
  c.flow_steps = 3;
  return c;
}

qm::Vocabulary tiny_vocab() {
  return qm::Vocabulary::build({"pick up the red block", "put the bowl on the plate"});
}

std::vector<std::uint8_t> test_image(int size, int salt) {
  std::vector<std::uint8_t> img(std::size_t(size) * size * 3);
  for (std::size_t i = 0; i < img.size(); ++i)
    img[i] = static_cast<std::uint8_t>((i * 131 + salt * 977 + (i / 7) * 3) % 256);
  return img;
}

template <class T>
qm::Batch<T> random_batch(const qm::ModelConfig& c, int B, int V, qm::Rng& rng) {
  qm::Batch<T> b;
  b.B = B;
  const int CP = c.cameras * c.patches_per_camera();
  b.patches.resize(std::size_t(B) * CP * c.patch_dim());
  for (auto& x : b.patches) x = T(2 * rng.uniform() - 1);
  b.words.resize(std::size_t(B) * c.max_words);
  for (auto& w : b.words) w = std::int32_t(rng.below(V));
  b.proprio.resize(std::size_t(B) * 8);
  for (auto& x : b.proprio) x = T(rng.normal());
  const std::size_t n = std::size_t(B) * c.horizon * c.action_dim;
  b.actions.resize(n);
  b.noise.resize(n);
  for (auto& x : b.actions) x = T(2 * rng.uniform() - 1);
  for (auto& x : b.noise) x = T(rng.normal());
  b.time.resize(B);
  for (auto& t : b.time) t = T(rng.uniform());
  if (c.waypoint_head) {
    b.waypoint.resize(std::size_t(B) * 3);
    for (auto& x : b.waypoint) x = T(rng.uniform() - 0.5);
  }
  return b;
}

std::string temp_path(const std::string& name) {
  return (std::filesystem::temp_directory_path() / ("qualm_model_test_" + name)).string();
}

}  // namespace

namespace {
// Whole-model check: the gradient of the total loss w.r.t. every parameter tensor (up to
// 40 elements of each, evenly spaced) against central differences, in float64. The bound on
// the relative error, 1e-3, is looser than a layer's 1e-4 for the larger O(h²) term of the
// composed graph; measured worst 1.8e-7 at v2 / v3 / v4 / native, 5000× inside it.
void check_whole_model(const qm::ModelConfig& c) {
  const auto vocab = tiny_vocab();
  const auto w = qm::Weights::init(c, vocab, 11);
  std::vector<double> P(w.data.begin(), w.data.end());
  // Larger output weights than the init's near-zero ones, so every path carries gradient.
  qm::Rng rng(12);
  for (const auto& t : w.tensors)
    if (t.name.find(".out.w") != std::string::npos)
      for (std::int64_t i = 0; i < t.size(); ++i) P[t.offset + i] = 0.3 * rng.normal();
  const auto batch = random_batch<double>(c, 2, vocab.size(), rng);
  qm::Graph<double> graph(c, w.tensors, 2);
  std::vector<double> G(P.size(), 0.0);
  graph.run(P.data(), G.data(), batch);
  const double h = 1e-5;
  for (const auto& t : w.tensors) {
    const std::int64_t step = std::max<std::int64_t>(1, t.size() / 40);
    double worst = 0, sum_abs = 0;
    for (std::int64_t i = 0; i < t.size(); i += step) {
      double& x = P[t.offset + i];
      const double keep = x;
      x = keep + h;
      const double lp = graph.run(P.data(), nullptr, batch).total;
      x = keep - h;
      const double lm = graph.run(P.data(), nullptr, batch).total;
      x = keep;
      const double num = (lp - lm) / (2 * h), a = G[t.offset + i];
      const double abs_err = std::abs(num - a);
      if (abs_err > 1e-7)
        worst = std::max(worst, abs_err / std::max(std::abs(num) + std::abs(a), 1e-6));
      sum_abs += std::abs(a);
    }
    EXPECT_LE(worst, 1e-3) << t.name;
    if (t.name == "word.emb") continue;  // rows of words the batch lacks get exactly zero
    if (t.name == "stem.conv2.b") {
      // A per-channel bias before the spatial softmax shifts all of that channel's logits:
      // its true gradient is zero, and float64 leaves ~1e-19 of rounding (measured).
      EXPECT_LT(sum_abs, 1e-12) << t.name;
    } else {
      // Every other tensor's gradient sums to ≥ 1.6e-5 here (measured): far above the
      // rounding residue a tensor without gradient would show (~1e-19, above).
      EXPECT_GT(sum_abs, 1e-10) << t.name << " receives no gradient";
    }
  }
}
}  // namespace

TEST(ModelGradient, WholeModelBothHeads) { check_whole_model(tiny_config()); }

TEST(ModelGradient, WholeModelFlowOnlyThreeHeadLayers) {
  auto c = tiny_config();
  c.l1_head = false;
  c.head_layers = 3;
  c.cameras = 1;
  check_whole_model(c);
}

TEST(ModelGradient, WholeModelWithWaypointHead) {
  auto c = tiny_config();
  c.waypoint_head = true;
  check_whole_model(c);
}

TEST(ModelGradient, WholeModelWithKeypointStem) {
  auto c = tiny_config();  // 16x16 images: stem maps 4x4x2, then 4x4x3
  c.keypoints = 3;
  c.stem_channels = 2;
  c.waypoint_head = true;
  EXPECT_EQ(c.tokens(), 2 * 4 + 2 + 4 + 1);
  check_whole_model(c);
}

TEST(ModelGradient, WaypointLossIsWeightedIntoTheTotal) {
  auto c = tiny_config();
  c.waypoint_head = true;
  const auto vocab = tiny_vocab();
  const auto w = qm::Weights::init(c, vocab, 3);
  qm::Rng rng(4);
  const auto batch = random_batch<float>(c, 2, vocab.size(), rng);
  qm::Graph<float> graph(c, w.tensors, 2);
  const qm::Losses one = graph.run(w.data.data(), nullptr, batch);
  graph.set_waypoint_weight(3.0);
  const qm::Losses three = graph.run(w.data.data(), nullptr, batch);
  EXPECT_GT(one.waypoint, 0.0);
  // The weight enters after the forward, which is the same kernels on the same values: the
  // waypoint loss is bit-equal.
  EXPECT_DOUBLE_EQ(one.waypoint, three.waypoint);
  // total = flow + l1 + weight · waypoint, three O(1) terms added in double: ~1e-16
  // (measured ≤ 7e-17); a weight left out would be off by 2 × 0.12.
  EXPECT_NEAR(three.total - three.action(), 3.0 * one.waypoint, 1e-12);
  EXPECT_NEAR(one.total - one.action(), one.waypoint, 1e-12);
}

// Data parallelism changes how the batch is computed, not what: a batch of 5 split into 3 + 2
// or 2 + 2 + 1 gives the whole batch's losses and gradient up to float rounding. The parts run
// products of other shapes (other blocking, other summation order) and their float32 sums are
// combined in another order: ~1e-7 relative per sum, growing with the graph's depth. Measured
// at v2 / v3 / v4 / native: losses ≤ 2.1e-8 relative, gradients ≤ 3.3e-7 of the largest
// gradient; the bound 1e-5 leaves 30× on the gradient.
TEST(Training, ShardedGraphEqualsOneGraph) {
  auto c = tiny_config();
  c.waypoint_head = true;
  c.keypoints = 3;
  c.stem_channels = 2;
  const auto vocab = tiny_vocab();
  const auto w = qm::Weights::init(c, vocab, 5);
  qm::Rng rng(6);
  const int B = 5;
  const auto batch = random_batch<float>(c, B, vocab.size(), rng);
  qm::Graph<float> one(c, w.tensors, B);
  std::vector<float> g1(w.data.size(), 0.0f);
  const qm::Losses l1 = one.run(w.data.data(), g1.data(), batch);
  for (int shards : {2, 3}) {
    qm::ShardedGraph sharded(c, w.tensors, B, shards);
    EXPECT_EQ(sharded.shards(), shards);
    std::vector<float> gs(w.data.size(), 1.0f);  // run() adds to what is there
    const qm::Losses ls = sharded.run(w.data.data(), gs.data(), batch);
    EXPECT_NEAR(ls.total, l1.total, 1e-5 * l1.total) << shards;
    EXPECT_NEAR(ls.flow, l1.flow, 1e-5 * l1.flow) << shards;
    EXPECT_NEAR(ls.l1, l1.l1, 1e-5 * l1.l1) << shards;
    EXPECT_NEAR(ls.waypoint, l1.waypoint, 1e-5 * l1.waypoint) << shards;
    double worst = 0, scale = 0;
    for (std::size_t i = 0; i < g1.size(); ++i) {
      worst = std::max(worst, double(std::abs(gs[i] - 1.0f - g1[i])));
      scale = std::max(scale, double(std::abs(g1[i])));
    }
    EXPECT_GT(scale, 0.0);
    EXPECT_LE(worst, 1e-5 * scale) << shards;
    // Without a gradient buffer it is a pure evaluation.
    EXPECT_NEAR(sharded.run(w.data.data(), nullptr, batch).total, l1.total, 1e-5 * l1.total);
  }
}

TEST(Training, WaypointSquashIsInvertibleAndBounded) {
  for (const std::array<float, 3> o :
       {std::array<float, 3>{0.01f, -0.02f, 0.005f}, {0.3f, 0.1f, -0.2f}, {0.f, 0.f, 0.f}}) {
    const auto y = qm::squash_waypoint(o);
    const float n = std::sqrt(y[0] * y[0] + y[1] * y[1] + y[2] * y[2]);
    EXPECT_LT(n, 1.f);
    const auto back = qm::unsquash_waypoint(y);
    // Float32 round trip: a few ulps of y, amplified by 1 / (1 − |y|) ≈ 8.5 at |y| = 0.88 in
    // unsquash (measured ≤ 3e-7 on values ≤ 0.3); 1e-5 leaves 30×.
    for (int i = 0; i < 3; ++i) EXPECT_NEAR(back[i], o[i], 1e-5f);
  }
  // Linear (x20) near the TCP: 1 cm is 0.2 of the unit. One float division either way
  // (measured equal); 1e-6 (~500 ulps of 0.0196) checks the slope, not the rounding.
  EXPECT_NEAR(qm::squash_waypoint({0.001f, 0.f, 0.f})[0], 0.001f / 0.051f, 1e-6f);
}

// ---- vocabulary ---------------------------------------------------------------------------

TEST(Vocabulary, UnknownWordsAndPadding) {
  const auto v = tiny_vocab();
  const auto ids = v.encode("Pick up the GREEN block!", 7);
  ASSERT_EQ(ids.size(), 7u);
  EXPECT_EQ(ids[0], v.id("pick"));
  EXPECT_EQ(ids[3], qm::Vocabulary::kUnk);  // "green" never seen
  EXPECT_EQ(ids[4], v.id("block"));
  EXPECT_EQ(ids[5], qm::Vocabulary::kPad);
  EXPECT_EQ(v.encode("pick up the red block", 2).size(), 2u);
  EXPECT_THROW(qm::Vocabulary::from_words({"a", "b"}), std::runtime_error);
}

// ---- weights file -------------------------------------------------------------------------

namespace {
std::string read_bytes(const std::string& p) {
  std::ifstream f(p, std::ios::binary);
  return std::string((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
}
void write_bytes(const std::string& p, const std::string& s) {
  std::ofstream f(p, std::ios::binary | std::ios::trunc);
  f.write(s.data(), static_cast<std::streamsize>(s.size()));
}
std::string load_error(const std::string& p) {
  try {
    qm::Weights::load(p);
  } catch (const std::runtime_error& e) {
    return e.what();
  }
  return "";
}
}  // namespace

TEST(WeightsFile, RoundTrip) {
  const auto w = qm::Weights::init(tiny_config(), tiny_vocab(), 3);
  const auto p = temp_path("roundtrip.qvla");
  w.save(p, {{"note", "test"}});
  nlohmann::json meta;
  const auto r = qm::Weights::load(p, &meta);
  EXPECT_EQ(r.data, w.data);
  EXPECT_EQ(r.vocab.words(), w.vocab.words());
  EXPECT_EQ(meta.at("note"), "test");
  EXPECT_EQ(nlohmann::json(r.config), nlohmann::json(w.config));
  std::filesystem::remove(p);
}

TEST(WeightsFile, RejectsEachKindOfCorruption) {
  const auto w = qm::Weights::init(tiny_config(), tiny_vocab(), 3);
  const auto p = temp_path("good.qvla"), bad = temp_path("bad.qvla");
  w.save(p);
  const std::string good = read_bytes(p);

  std::string s = good;
  s[0] = 'X';
  write_bytes(bad, s);
  EXPECT_NE(load_error(bad).find("bad magic"), std::string::npos) << load_error(bad);

  s = good;
  s[8] = 9;  // version
  write_bytes(bad, s);
  EXPECT_NE(load_error(bad).find("version 9"), std::string::npos) << load_error(bad);

  s = good;
  s[s.size() - 100] ^= 0x40;  // a data byte
  write_bytes(bad, s);
  EXPECT_NE(load_error(bad).find("checksum"), std::string::npos) << load_error(bad);

  // A tensor with a different shape (valid file, wrong for its config): the loader names it.
  auto tensors = w.tensors;
  auto& t = tensors[3];  // proprio.w [8, D]
  ASSERT_EQ(t.name, "proprio.w");
  t.shape = {4, 16};  // same element count, wrong shape
  nlohmann::json h;
  h["kind"] = "qualm-vla-weights";
  h["config"] = w.config;
  h["vocab"] = w.vocab.words();
  qm::write_tensor_file(bad, h, tensors, w.data.data());
  EXPECT_NE(load_error(bad).find("'proprio.w' has shape [4,16]"), std::string::npos)
      << load_error(bad);
  tensors = w.tensors;
  tensors[3].shape = {9, 8};
  qm::write_tensor_file(bad, h, tensors, w.data.data());
  EXPECT_NE(load_error(bad).find("proprio.w"), std::string::npos) << load_error(bad);

  // Truncated anywhere: an error, never a crash.
  for (std::size_t cut : {std::size_t(0), std::size_t(5), std::size_t(15), std::size_t(30),
                          good.size() / 2, good.size() - 9, good.size() - 1}) {
    write_bytes(bad, good.substr(0, cut));
    const auto e = load_error(bad);
    EXPECT_FALSE(e.empty()) << "cut at " << cut;
  }
  write_bytes(bad, good.substr(0, good.size() - 1));
  EXPECT_NE(load_error(bad).find("truncated"), std::string::npos) << load_error(bad);
  // Garbage in the JSON header.
  s = good;
  s[24] = '\x01';
  write_bytes(bad, s);
  EXPECT_FALSE(load_error(bad).empty());
  EXPECT_THROW(qm::Weights::load(temp_path("does_not_exist")), std::runtime_error);
  std::filesystem::remove(p);
  std::filesystem::remove(bad);
}

// ---- uncertainty query --------------------------------------------------------------------

namespace {
struct QueryFixture {
  qm::Weights w;
  std::vector<std::uint8_t> a, b;
  qm::Observation obs;
  explicit QueryFixture(std::uint64_t seed = 21, const qm::ModelConfig& config = tiny_config())
      : w(qm::Weights::init(config, tiny_vocab(), seed)) {
    // Non-trivial heads (init has near-zero outputs).
    qm::Rng rng(seed + 1);
    for (const auto& t : w.tensors)
      if (t.name.find(".out.w") != std::string::npos)
        for (std::int64_t i = 0; i < t.size(); ++i)
          w.data[t.offset + i] = float(0.3 * rng.normal());
    a = test_image(16, 1);
    b = test_image(16, 2);
    obs.agentview = a.data();
    obs.wrist = b.data();
    obs.image_size = 16;
    obs.proprio = {0.1f, -0.2f, 0.3f, 0, 0, 0.5f, 0.01f, 0.01f};
    obs.instruction = "pick up the red block";
  }
  // The first query of a fresh episode with this config and seed.
  qm::QueryResult first_query(const qm::QueryConfig& q, std::uint64_t seed) const {
    qm::InferenceState state(w, q, seed);
    qm::QueryResult r;
    qm::query(w, state, obs, r);
    return r;
  }
};

float max_abs_diff(const std::vector<float>& x, const std::vector<float>& y) {
  float m = 0;
  for (std::size_t i = 0; i < x.size(); ++i) m = std::max(m, std::abs(x[i] - y[i]));
  return m;
}
}  // namespace

// Thresholds for "differs" (1e-4, 1e-5 below) sit between rounding and the effect: chunks
// the same computation gives in another batch layout differ by ≤ 4.8e-7 (float rounding,
// BatchOfOnePlusKEqualsSeparateCalls), while each difference asserted here measured ≥ 6.6e-3
// at every level. "Equal" between two queries of one build is EXPECT_EQ where both run the
// same kernels on the same rows (bit-equal by construction), and a float tolerance where
// the rows sit elsewhere in the batch.
TEST(Query, ShapesAndPerturbationChangesOutputs) {
  QueryFixture f;
  qm::QueryConfig q;
  q.K = 3;
  q.sigma = 0.5f;
  qm::InferenceState st(f.w, q, 7);
  qm::QueryResult r;
  qm::query(f.w, st, f.obs, r);
  const int Hd = 3 * 7;
  ASSERT_EQ(r.nominal.size(), std::size_t(Hd));
  ASSERT_EQ(r.perturbed.size(), std::size_t(3 * Hd));
  ASSERT_EQ(r.sampled.size(), std::size_t(3 * Hd));
  for (int k = 0; k < 3; ++k) {
    std::vector<float> pk(r.perturbed.begin() + k * Hd, r.perturbed.begin() + (k + 1) * Hd);
    std::vector<float> sk(r.sampled.begin() + k * Hd, r.sampled.begin() + (k + 1) * Hd);
    EXPECT_GT(max_abs_diff(pk, r.nominal), 1e-4f) << "perturbed " << k;
    EXPECT_GT(max_abs_diff(sk, r.nominal), 1e-4f) << "sampled " << k;
  }
  for (float v : r.nominal) EXPECT_TRUE(std::isfinite(v));
}

TEST(Query, SigmaZeroEqualsNominal) {
  QueryFixture f;
  for (auto head : {qm::Head::flow, qm::Head::l1}) {
    qm::QueryConfig q;
    q.head = head;
    q.K = 4;
    q.sigma = 0.0f;
    qm::InferenceState st(f.w, q, 5);
    qm::QueryResult r;
    qm::query(f.w, st, f.obs, r);
    // Zero noise: the perturbed rows compute the nominal's values at other rows of the batch,
    // equal to float rounding as in BatchOfOnePlusKEqualsSeparateCalls (measured ≤ 2.4e-7).
    for (int k = 0; k < 4; ++k)
      for (std::size_t i = 0; i < r.nominal.size(); ++i)
        EXPECT_NEAR(r.perturbed[k * r.nominal.size() + i], r.nominal[i], 1e-5f)
            << qm::head_name(head) << " k=" << k;
    EXPECT_EQ(r.sampled.empty(), head == qm::Head::l1);
  }
}

TEST(Query, StartNoiseScaleMovesOnlyTheSharedStart) {
  QueryFixture f;
  qm::QueryConfig q;
  q.K = 3;
  q.sigma = 0.3f;
  qm::QueryConfig q0 = q;
  q0.start_noise_scale = 0.0f;
  const auto rf = f.first_query(q, 9), ra = f.first_query(q0, 9), rb = f.first_query(q0, 10);
  // x0 = 0: the nominal chunk no longer depends on the episode's random stream ...
  EXPECT_EQ(ra.nominal, rb.nominal);
  EXPECT_GT(max_abs_diff(ra.nominal, rf.nominal), 1e-4f);
  // ... the perturbed chunks still differ from it by the activation noise alone ...
  EXPECT_GT(max_abs_diff(ra.perturbed, rb.perturbed), 1e-5f);
  // ... and the sampled chunks keep N(0, I) starts drawn from the same stream.
  EXPECT_EQ(ra.sampled, rf.sampled);
  q0.start_noise_scale = -0.5f;
  EXPECT_THROW(qm::InferenceState(f.w, q0, 9), std::invalid_argument);
}

TEST(Query, SampledStartNoiseScaleMovesOnlyTheSampledChunks) {
  QueryFixture f;
  qm::QueryConfig q;
  q.K = 3;
  q.sigma = 0.3f;
  qm::QueryConfig qs = q;
  qs.start_noise_scale = 0.0f;
  qs.sampled_start_noise_scale = 0.0f;
  const auto rf = f.first_query(q, 9), rz = f.first_query(qs, 9);
  // Every sampled chunk now starts at x0 = 0 on the unperturbed model: it is the nominal,
  // computed at other rows of the batch (float rounding as in the batching test; measured
  // ≤ 1.2e-7).
  const std::size_t n = rz.nominal.size();
  for (int k = 0; k < 3; ++k)
    for (std::size_t i = 0; i < n; ++i)
      EXPECT_NEAR(rz.sampled[k * n + i], rz.nominal[i], 1e-5f) << "k=" << k;
  // Only the sampled chunks move with their scale: the executed chunk does not.
  qm::QueryConfig qh = q;
  qh.sampled_start_noise_scale = 0.5f;
  const auto rh = f.first_query(qh, 9);
  EXPECT_EQ(rh.nominal, rf.nominal);
  EXPECT_EQ(rh.perturbed, rf.perturbed);
  EXPECT_GT(max_abs_diff(rh.sampled, rf.sampled), 1e-4f);
  qh.sampled_start_noise_scale = -1.0f;
  EXPECT_THROW(qm::InferenceState(f.w, qh, 9), std::invalid_argument);
}

// What the robot executes depends on the episode seed alone: K, sigma, the perturbed
// layers and sampling each draw from streams of their own, so an evaluation that scores
// more detectors (or other layers) runs the same rollout. Over three queries, so a later
// query's start noise is covered too. The nominal sits in row 0 of a batch whose size
// changes with K and sampling: equal to float rounding (the 1e-5 of the tests above).
TEST(Query, ExecutedChunkDependsOnTheSeedAloneNotOnTheDetectors) {
  QueryFixture f;
  auto nominals = [&](const qm::QueryConfig& q) {
    qm::InferenceState state(f.w, q, 13);
    std::vector<std::vector<float>> out;
    qm::QueryResult r;
    for (int i = 0; i < 3; ++i) {
      qm::query(f.w, state, f.obs, r);
      out.push_back(r.nominal);
    }
    return out;
  };
  qm::QueryConfig base;
  base.K = 2;
  base.sigma = 0.25f;
  const auto reference = nominals(base);
  std::vector<qm::QueryConfig> others(5, base);
  others[4].K = 0;  // the nominal alone: no perturbed or sampled chunk at all
  others[0].K = 5;
  others[1].sigma = 1.0f;
  others[2].site_begin = 1;  // the tiny model's later layers only
  others[3].sampling = false;
  for (std::size_t c = 0; c < others.size(); ++c) {
    const auto got = nominals(others[c]);
    for (int i = 0; i < 3; ++i)
      EXPECT_LE(max_abs_diff(got[i], reference[i]), 1e-5f) << "config " << c << " query " << i;
  }
  // The seed still matters.
  qm::InferenceState other_seed(f.w, base, 14);
  qm::QueryResult r;
  qm::query(f.w, other_seed, f.obs, r);
  EXPECT_GT(max_abs_diff(r.nominal, reference[0]), 1e-4f);
}

TEST(Query, NoiseReusedWithinEpisodeAndRedrawnAcrossEpisodes) {
  QueryFixture f;
  qm::QueryConfig q;
  q.head = qm::Head::l1;  // deterministic head: outputs depend on the noise only
  q.K = 3;
  q.sigma = 0.3f;
  q.site_begin = 1;
  qm::InferenceState st(f.w, q, 100);
  EXPECT_EQ(st.site_noise(0, 0), nullptr);  // layer 0 is not a site
  ASSERT_NE(st.site_noise(2, 1), nullptr);
  const auto Tn = f.w.config.tokens(), F = f.w.config.mlp;
  std::vector<float> eps0(st.site_noise(1, 1), st.site_noise(1, 1) + Tn * F);
  qm::QueryResult r1, r2, r3, r4;
  qm::query(f.w, st, f.obs, r1);
  qm::query(f.w, st, f.obs, r2);
  EXPECT_EQ(r1.perturbed, r2.perturbed);  // same noise at step 2 as at step 1
  EXPECT_TRUE(std::equal(eps0.begin(), eps0.end(), st.site_noise(1, 1)));
  st.reset(101);
  qm::query(f.w, st, f.obs, r3);
  EXPECT_GT(max_abs_diff(r3.perturbed, r1.perturbed), 1e-5f);  // new episode, new noise
  EXPECT_FALSE(std::equal(eps0.begin(), eps0.end(), st.site_noise(1, 1)));
  EXPECT_EQ(r3.nominal, r1.nominal);
  st.reset(100);
  qm::query(f.w, st, f.obs, r4);
  EXPECT_EQ(r4.perturbed, r1.perturbed);  // same episode seed, same noise
  // Noise statistics: std ≈ sigma. A sampling outcome: 208 draws from qualm's seeded Rng
  // (the same stream on every CPU, up to libm's last bits), so the estimate's standard error is
  // 0.3 / sqrt(2 · 208) ≈ 0.015; measured 0.321 at every level (1.4 SE), the bound 3.4 SE.
  double s2 = 0;
  for (int i = 0; i < Tn * F; ++i) s2 += double(st.site_noise(0, 1)[i]) * st.site_noise(0, 1)[i];
  EXPECT_NEAR(std::sqrt(s2 / (Tn * F)), 0.3, 0.05);
}

TEST(Query, SameSeedSameOutputsBitForBit) {
  QueryFixture f;
  qm::QueryConfig q;
  q.K = 5;
  qm::InferenceState s1(f.w, q, 42), s2(f.w, q, 42);
  for (int step = 0; step < 3; ++step) {
    qm::QueryResult a, b;
    qm::query(f.w, s1, f.obs, a);
    qm::query(f.w, s2, f.obs, b);
    EXPECT_EQ(a.nominal, b.nominal);
    EXPECT_EQ(a.perturbed, b.perturbed);
    EXPECT_EQ(a.sampled, b.sampled);
  }
  // The flow start noise is drawn per query: consecutive queries differ.
  qm::QueryResult a, b;
  qm::query(f.w, s1, f.obs, a);
  qm::query(f.w, s1, f.obs, b);
  EXPECT_GT(max_abs_diff(a.nominal, b.nominal), 1e-5f);
}

// On two threads the batched query runs as two halves side by side (backbone sequences
// and head chunks); both layouts must equal one sequence at a time. Float rounding: the
// batched products have other row counts, so Eigen blocks them differently and sums round
// differently (about an ulp per product, through every layer and flow step). Chunk values
// reach |x| ≈ 4.5, where a float ulp is 4.8e-7: measured max 4.8e-7 (one ulp) at v2 / v3 /
// v4 / native, at 1 and 2 threads; 1e-5 (20 ulps there) leaves 20×.
TEST(Query, BatchOfOnePlusKEqualsSeparateCalls) {
  auto with_stem = tiny_config();
  with_stem.keypoints = 3;
  with_stem.stem_channels = 2;
  const int threads_before = qm::threads();
  for (int threads : {1, 2}) {
    qm::set_threads(threads);
    for (const auto& config : {tiny_config(), with_stem}) {
      QueryFixture f(21, config);
      for (auto head : {qm::Head::flow, qm::Head::l1}) {
        for (int begin : {0, 1}) {
          for (int K : {1, 4}) {
            qm::QueryConfig q;
            q.head = head;
            q.K = K;
            q.sigma = 0.4f;
            q.site_begin = begin;
            qm::InferenceState batched(f.w, q, 9), single(f.w, q, 9);
            single.set_unbatched(true);
            for (int step = 0; step < 2; ++step) {
              qm::QueryResult a, b;
              qm::query(f.w, batched, f.obs, a);
              qm::query(f.w, single, f.obs, b);
              const std::string at = "threads " + std::to_string(threads) + " K " +
                                     std::to_string(K) + " begin " + std::to_string(begin);
              EXPECT_LE(max_abs_diff(a.nominal, b.nominal), 1e-5f) << at;
              EXPECT_LE(max_abs_diff(a.perturbed, b.perturbed), 1e-5f) << at;
              EXPECT_LE(max_abs_diff(a.sampled, b.sampled), 1e-5f) << at;
            }
          }
        }
      }
    }
  }
  qm::set_threads(threads_before);
}

TEST(Query, PrecomputedW2EpsEqualsNoiseBeforeFc2) {
  QueryFixture f;
  qm::QueryConfig q;
  q.K = 3;
  q.sigma = 0.5f;
  qm::InferenceState fast(f.w, q, 3), direct(f.w, q, 3);
  direct.set_direct_perturbation(true);
  qm::QueryResult a, b;
  qm::query(f.w, fast, f.obs, a);
  qm::query(f.w, direct, f.obs, b);
  // fc2(g) + W2·eps against fc2(g + eps): the same sum grouped differently, float rounding
  // (measured ≤ 1.8e-7 at every level; 1e-5 leaves 55×).
  EXPECT_LE(max_abs_diff(a.perturbed, b.perturbed), 1e-5f);
  EXPECT_GT(max_abs_diff(a.perturbed, std::vector<float>(a.perturbed.size(), 0.0f)), 0.0f);
}

TEST(Query, ObserverSeesNamedSites) {
  QueryFixture f;
  qm::QueryConfig q;
  q.K = 2;
  qm::InferenceState st(f.w, q, 1);
  std::vector<std::string> names;
  int hidden_cols = 0;
  qm::QueryResult r;
  qm::query(f.w, st, f.obs, r, [&](const char* name, int layer, const float*, int rows, int cols) {
    names.push_back(std::string(name) + "/" + std::to_string(layer));
    if (std::string(name) == "backbone.mlp.hidden") {
      hidden_cols = cols;
      EXPECT_EQ(rows, 3 * f.w.config.tokens());
    }
  });
  EXPECT_NE(std::find(names.begin(), names.end(), "backbone.mlp.hidden/1"), names.end());
  EXPECT_NE(std::find(names.begin(), names.end(), "head.out/2"), names.end());
  EXPECT_EQ(hidden_cols, f.w.config.mlp);
}

TEST(Query, RejectsBadConfigAndInput) {
  QueryFixture f;
  qm::QueryConfig q;
  q.site_end = 5;
  EXPECT_THROW(qm::InferenceState(f.w, q, 1), std::invalid_argument);
  q = {};
  q.K = -1;
  EXPECT_THROW(qm::InferenceState(f.w, q, 1), std::invalid_argument);
  q.K = 65;
  EXPECT_THROW(qm::InferenceState(f.w, q, 1), std::invalid_argument);
  q = {};
  qm::InferenceState st(f.w, q, 1);
  auto obs = f.obs;
  obs.image_size = 32;
  qm::QueryResult r;
  EXPECT_THROW(qm::query(f.w, st, obs, r), std::invalid_argument);
}

// ---- training -----------------------------------------------------------------------------

namespace {
// A tiny dataset: 2 tasks with distinct images, instructions and action patterns.
std::vector<qualm::demos::Demo> tiny_demos(int per_task, int steps) {
  std::vector<qualm::demos::Demo> demos;
  for (int task = 0; task < 2; ++task)
    for (int e = 0; e < per_task; ++e) {
      qualm::demos::Demo d;
      d.suite = "goal";
      d.task = task;
      d.seed = std::uint64_t(task * 100 + e);
      d.instruction = task ? "put the bowl on the plate" : "pick up the red block";
      d.image_width = d.image_height = 16;
      d.success = true;
      for (int s = 0; s < steps; ++s) {
        qualm::demos::DemoStep st;
        st.agentview = test_image(16, task * 10 + s);
        st.wrist = test_image(16, task * 10 + s + 5);
        for (int i = 0; i < 8; ++i) st.proprio[i] = 0.1f * float(s) + 0.05f * float(i * (task + 1));
        for (int i = 0; i < 7; ++i)
          st.action[i] = 0.6f * std::sin(0.7f * float(s) + float(i) + 2.0f * float(task));
        d.steps.push_back(std::move(st));
      }
      demos.push_back(std::move(d));
    }
  return demos;
}
}  // namespace

TEST(Training, ChunkTargetsRepeatTheLastAction) {
  const auto demos = tiny_demos(1, 4);
  std::array<float, 7 * 3> chunk{};
  qm::action_chunk(demos[0], 2, 3, chunk.data());
  for (int i = 0; i < 7; ++i) {
    EXPECT_EQ(chunk[i], demos[0].steps[2].action[i]);
    EXPECT_EQ(chunk[7 + i], demos[0].steps[3].action[i]);
    EXPECT_EQ(chunk[14 + i], demos[0].steps[3].action[i]);  // past the end: last action
  }
}

// A training outcome, so its bounds are set from measurements. Every instruction set takes
// its own trajectory (rounding differences grow through training), so the run must converge
// with room to spare, not just on one CPU. At 300 steps it did not: the chunk error was
// 0.072 / 0.081 / 0.140 / 0.084 at v2 / v3 / v4 / native against the bound 0.1, and the L1
// ratio reached 0.094 against 0.1. With 1000 steps (0.5-0.7 s), over seeds 1-10 at all four
// levels: final L1 loss / first ≤ 0.034 (bound 0.1), final flow loss / first ≤ 0.17 (bound
// 1/3), mean chunk error over the 12 training chunks ≤ 0.012 (bound 0.05; untrained ≈ 0.38).
// For seed 1, the one run here: 0.016-0.028, 0.031-0.040 and 0.0044-0.0073.
TEST(Training, TinyModelOverfitsTinyDataset) {
  const auto demos = tiny_demos(2, 6);  // the two demos of a task are identical
  auto c = tiny_config();
  c.width = 16;
  c.mlp = 32;
  c.head_mlp = 32;
  qm::TrainConfig t;
  t.steps = 1000;
  t.batch = 8;
  t.lr = 3e-3;
  t.warmup = 20;
  t.weight_decay = 0.0;
  t.val_demos = 0;
  t.seed = 1;
  t.log_every = 0;
  auto result = qm::train(demos, c, t);
  ASSERT_GE(result.history.size(), 2u);
  const double first = result.history.front().l1, last = result.history.back().l1;
  EXPECT_LT(last, first / 10) << "L1 loss " << first << " -> " << last;
  const double ffirst = result.history.front().flow, flast = result.history.back().flow;
  EXPECT_LT(flast, ffirst / 3) << "flow loss " << ffirst << " -> " << flast;
  // The trained L1 head reproduces the training chunks: mean absolute error over every
  // (task, step).
  qm::QueryConfig q;
  q.head = qm::Head::l1;
  q.K = 1;
  q.sigma = 0;
  qm::InferenceState st(result.weights, q, 1);
  double err = 0;
  int chunks = 0;
  for (int task = 0; task < 2; ++task) {
    const auto& d = demos[task * 2];
    for (int step = 0; step < int(d.steps.size()); ++step, ++chunks) {
      const auto& s = d.steps[step];
      qm::Observation obs{s.agentview.data(), s.wrist.data(), 16, s.proprio, d.instruction};
      qm::QueryResult r;
      qm::query(result.weights, st, obs, r);
      std::array<float, 21> want{};
      qm::action_chunk(d, step, 3, want.data());
      for (int i = 0; i < 21; ++i) err += std::abs(r.nominal[i] - want[i]) / 21;
    }
  }
  err /= chunks;
  EXPECT_LT(err, 0.05) << "mean chunk error over " << chunks << " training chunks";
}

TEST(Training, CheckpointResumeContinuesTheSameRun) {
  const auto demos = tiny_demos(2, 4);
  const auto c = tiny_config();
  qm::TrainConfig t;
  t.steps = 20;
  t.batch = 4;
  t.val_demos = 1;
  t.log_every = 0;
  t.seed = 3;
  const auto full = qm::train(demos, c, t);
  const auto ckpt = temp_path("ckpt");
  qm::TrainConfig a = t;
  a.stop_after = 10;
  a.checkpoint = ckpt;
  qm::train(demos, c, a);
  qm::TrainConfig b = t;
  b.checkpoint = ckpt;
  b.resume = true;
  const auto resumed = qm::train(demos, c, b);
  // Exact: one build, one thread count, and each step's batch and noise depend on (seed,
  // step) only, so the resumed run repeats the same float operations.
  float md = 0;
  std::size_t mi = 0;
  for (std::size_t i = 0; i < full.weights.data.size(); ++i)
    if (std::abs(resumed.weights.data[i] - full.weights.data[i]) > md)
      md = std::abs(resumed.weights.data[i] - full.weights.data[i]), mi = i;
  EXPECT_EQ(md, 0.0f) << "at " << mi << " full " << full.weights.data[mi] << " resumed "
                      << resumed.weights.data[mi];
  EXPECT_EQ(resumed.weights.data, full.weights.data);
  EXPECT_GE(full.val_loss, 0.0);  // it was computed (-1 means none)
  std::filesystem::remove(ckpt);
  std::filesystem::remove(ckpt + ".opt");
}

// Fine-tuning starts from the given weights with their input normalisation, even on a
// dataset whose proprio statistics differ; another vocabulary is refused.
TEST(Training, InitStartsFromTheGivenWeightsAndKeepsTheirNormalisation) {
  const auto demos = tiny_demos(2, 4);
  const auto c = tiny_config();
  qm::TrainConfig t;
  t.steps = 30;
  t.batch = 4;
  t.val_demos = 0;
  t.log_every = 0;
  t.seed = 3;
  const auto base = qm::train(demos, c, t);
  const auto path = temp_path("init.qvla");
  base.weights.save(path);

  auto shifted = demos;  // other proprio statistics, same instructions
  for (auto& d : shifted)
    for (auto& st : d.steps) st.proprio[0] += 0.5f;
  qm::TrainConfig f = t;
  f.init = path;
  f.steps = 1;
  f.lr = 1e-12;  // a step that changes (almost) nothing
  const auto tuned = qm::train(shifted, c, f);
  EXPECT_EQ(tuned.weights.config.proprio_mean, base.weights.config.proprio_mean);
  EXPECT_EQ(tuned.weights.config.proprio_std, base.weights.config.proprio_std);
  double max_diff = 0;
  for (std::size_t i = 0; i < base.weights.data.size(); ++i)
    max_diff = std::max(max_diff, double(std::abs(tuned.weights.data[i] - base.weights.data[i])));
  // Adam moves each weight by at most about the step's lr (1e-12, less in the warm-up),
  // below the float ulp of the weights: measured max_diff 0 at every level. 1e-6 would
  // still catch a step at the normal lr (1e-3).
  EXPECT_LT(max_diff, 1e-6);

  auto other = demos;
  for (auto& d : other) d.instruction = "open the drawer";
  EXPECT_THROW(qm::train(other, c, f), std::runtime_error);
  std::filesystem::remove(path);
}

TEST(WeightsFile, HeadVariantsKeepTheSharedBackbone) {
  QueryFixture f;
  const auto flow = f.w.with_heads(true, false), l1 = f.w.with_heads(false, true);
  EXPECT_FALSE(flow.config.l1_head);
  EXPECT_LT(flow.parameter_count(), f.w.parameter_count());
  for (const auto& t : flow.tensors) EXPECT_EQ(t.name.rfind("l1.", 0), std::string::npos) << t.name;
  EXPECT_THROW(flow.with_heads(false, true), std::invalid_argument);
  // The variant answers exactly as the joint model does with that head: the same weights
  // through the same kernels and batch layout, so bit-equal.
  for (const auto* v : {&flow, &l1}) {
    qm::QueryConfig q;
    q.head = v == &flow ? qm::Head::flow : qm::Head::l1;
    q.K = 2;
    qm::InferenceState a(f.w, q, 4), b(*v, q, 4);
    qm::QueryResult ra, rb;
    qm::query(f.w, a, f.obs, ra);
    qm::query(*v, b, f.obs, rb);
    EXPECT_EQ(ra.nominal, rb.nominal);
    EXPECT_EQ(ra.perturbed, rb.perturbed);
  }
}

// ---- several robots' queries in one pass (query_batch) ------------------------------------

namespace {
// Robot i's observation: its own images, proprio and instruction.
struct RobotInputs {
  std::vector<std::uint8_t> a, b;
  qm::Observation obs;
  explicit RobotInputs(int i) : a(test_image(16, 10 + 2 * i)), b(test_image(16, 11 + 2 * i)) {
    obs.agentview = a.data();
    obs.wrist = b.data();
    obs.image_size = 16;
    obs.proprio = {0.1f * i, -0.2f, 0.3f, 0, 0, 0.5f - 0.1f * i, 0.01f, 0.01f};
    obs.instruction = i % 2 ? "put the bowl on the plate" : "pick up the red block";
  }
};
}  // namespace

// A batch of robots answers as each robot alone would: per robot its own perturbation
// noise and random streams, over three queries (the streams advance as query()'s), with
// the batch's members in another order at the second query and the last robot left out
// of the third (it then queries alone, still in step with its reference). Float rounding
// as BatchOfOnePlusKEqualsSeparateCalls: the rows sit elsewhere in a larger batch.
TEST(QueryBatch, EachRobotEqualsItsOwnQuery) {
  auto with_stem = tiny_config();
  with_stem.keypoints = 3;
  with_stem.stem_channels = 2;
  const int threads_before = qm::threads();
  qm::BatchWorkspace workspace;  // reused across shapes: it reallocates as needed
  for (int threads : {1, 2}) {
    qm::set_threads(threads);
    for (const auto& config : {tiny_config(), with_stem}) {
      QueryFixture f(21, config);
      for (auto head : {qm::Head::flow, qm::Head::l1}) {
        for (int begin : {0, 1}) {
          for (int K : {0, 1, 4}) {
            for (int n = 1; n <= 4; ++n) {
              qm::QueryConfig q;
              q.head = head;
              q.K = K;
              q.sigma = 0.4f;
              q.site_begin = begin;
              std::vector<RobotInputs> inputs;
              std::vector<qm::InferenceState> alone, batched;
              for (int i = 0; i < n; ++i) {
                inputs.emplace_back(i);
                qm::QueryConfig qi = q;
                qi.start_noise_scale = 0.5f + 0.25f * i;  // may differ within a batch
                alone.emplace_back(f.w, qi, 1000 + 17 * i);
                batched.emplace_back(f.w, qi, 1000 + 17 * i);
              }
              for (int step = 0; step < 3; ++step) {
                std::vector<int> members(n);
                for (int i = 0; i < n; ++i) members[i] = step == 1 ? n - 1 - i : i;
                if (step == 2 && n > 1) members.pop_back();
                std::vector<qm::InferenceState*> states;
                std::vector<qm::Observation> obs;
                for (int i : members) {
                  states.push_back(&batched[i]);
                  obs.push_back(inputs[i].obs);
                }
                std::vector<qm::QueryResult> got(members.size());
                qm::query_batch(f.w, workspace, states, obs, got);
                if (step == 2 && n > 1) {  // the robot left out queries alone
                  qm::QueryResult last;
                  qm::query(f.w, batched[n - 1], inputs[n - 1].obs, last);
                  got.push_back(last);
                  members.push_back(n - 1);
                }
                for (std::size_t m = 0; m < members.size(); ++m) {
                  const int i = members[m];
                  qm::QueryResult want;
                  qm::query(f.w, alone[i], inputs[i].obs, want);
                  const std::string at = "threads " + std::to_string(threads) + " K " +
                                         std::to_string(K) + " begin " + std::to_string(begin) +
                                         " robots " + std::to_string(n) + " robot " +
                                         std::to_string(i) + " step " + std::to_string(step);
                  ASSERT_EQ(got[m].nominal.size(), want.nominal.size()) << at;
                  ASSERT_EQ(got[m].perturbed.size(), want.perturbed.size()) << at;
                  ASSERT_EQ(got[m].sampled.size(), want.sampled.size()) << at;
                  EXPECT_EQ(got[m].K, K) << at;
                  EXPECT_LE(max_abs_diff(got[m].nominal, want.nominal), 1e-5f) << at;
                  EXPECT_LE(max_abs_diff(got[m].perturbed, want.perturbed), 1e-5f) << at;
                  EXPECT_LE(max_abs_diff(got[m].sampled, want.sampled), 1e-5f) << at;
                  EXPECT_EQ(batched[i].step(), alone[i].step()) << at;
                }
              }
            }
          }
        }
      }
    }
  }
  qm::set_threads(threads_before);
  EXPECT_GE(workspace.capacity(), 2);
}

// The robots of a batch differ (their own noise, observations and start noise): a
// batch that mixed up rows would fail EachRobotEqualsItsOwnQuery, and this shows that
// test can fail. Two robots with the same observation but different episode seeds get
// different chunks; the same seed, the same chunks.
TEST(QueryBatch, RobotsKeepTheirOwnSeeds) {
  QueryFixture f;
  qm::QueryConfig q;
  q.K = 3;
  q.sigma = 0.5f;
  qm::InferenceState a(f.w, q, 5), b(f.w, q, 6), c(f.w, q, 5);
  std::vector<qm::InferenceState*> states = {&a, &b, &c};
  std::vector<qm::Observation> obs(3, f.obs);
  std::vector<qm::QueryResult> out(3);
  qm::BatchWorkspace workspace;
  qm::query_batch(f.w, workspace, states, obs, out);
  EXPECT_GT(max_abs_diff(out[0].nominal, out[1].nominal), 1e-4f);
  EXPECT_GT(max_abs_diff(out[0].perturbed, out[1].perturbed), 1e-4f);
  EXPECT_LE(max_abs_diff(out[0].nominal, out[2].nominal), 1e-5f);
  EXPECT_LE(max_abs_diff(out[0].perturbed, out[2].perturbed), 1e-5f);
  EXPECT_LE(max_abs_diff(out[0].sampled, out[2].sampled), 1e-5f);
}

// A batch is refused as a whole, before any state advances.
TEST(QueryBatch, RejectsMismatchedBatchesBeforeAnyStateChanges) {
  QueryFixture f;
  qm::QueryConfig q;
  q.K = 2;
  qm::QueryConfig other_k = q, other_layers = q, other_sigma = q;
  other_k.K = 3;
  other_layers.site_begin = 1;
  other_sigma.sigma = 0.9f;
  EXPECT_FALSE(qm::batchable(q, other_k));
  EXPECT_FALSE(qm::batchable(q, other_layers));
  EXPECT_TRUE(qm::batchable(q, other_sigma));
  qm::InferenceState a(f.w, q, 1), b(f.w, other_k, 2), c(f.w, other_layers, 3);
  qm::BatchWorkspace workspace;
  auto run = [&](std::vector<qm::InferenceState*> states, std::vector<qm::Observation> obs,
                 std::size_t results) {
    std::vector<qm::QueryResult> out(results);
    qm::query_batch(f.w, workspace, states, obs, out);
  };
  EXPECT_THROW(run({&a, &b}, {f.obs, f.obs}, 2), std::invalid_argument);
  EXPECT_THROW(run({&a, &c}, {f.obs, f.obs}, 2), std::invalid_argument);
  EXPECT_THROW(run({&a, &a}, {f.obs, f.obs}, 2), std::invalid_argument);
  EXPECT_THROW(run({&a, nullptr}, {f.obs, f.obs}, 2), std::invalid_argument);
  EXPECT_THROW(run({&a}, {f.obs, f.obs}, 2), std::invalid_argument);
  EXPECT_THROW(run({&a}, {f.obs}, 2), std::invalid_argument);
  qm::InferenceState d(f.w, other_sigma, 4);
  auto small = f.obs;
  small.image_size = 8;
  EXPECT_THROW(run({&a, &d}, {f.obs, small}, 2), std::invalid_argument);
  const auto other_weights = qm::Weights::init(tiny_config(), tiny_vocab(), 99);
  qm::InferenceState e(other_weights, q, 5);
  EXPECT_THROW(run({&a, &e}, {f.obs, f.obs}, 2), std::invalid_argument);
  for (const auto* s : {&a, &b, &c, &d}) EXPECT_EQ(s->step(), 0);
  run({&a, &d}, {f.obs, f.obs}, 2);  // sigma may differ
  EXPECT_EQ(a.step(), 1);
  EXPECT_EQ(d.step(), 1);
}
