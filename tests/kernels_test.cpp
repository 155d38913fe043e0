// The model's hand-written float kernels (model/gemm.hpp, the float attention in
// model/layers.cpp) against double-precision references.
//
// Tolerances are forward-error bounds, not figures that held on one CPU: a float dot
// product of n terms computed in any order, with or without FMA, is within
// γ_n · Σ|x_k·y_k| of the exact value (γ_n = n·u / (1 − n·u), u = 2⁻²⁴; Higham, Accuracy
// and Stability of Numerical Algorithms, §3.1), so the bound holds on every instruction set
// scripts/test-isa builds for.
#include "model/gemm.hpp"
#include "model/layers.hpp"
#include "model/rng.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <vector>

namespace qm = qualm::model;

namespace {

double gamma(int n) {
  const double u = std::ldexp(1.0, -24);
  return n * u / (1 - n * u);
}

std::vector<float> random(std::size_t n, std::uint64_t seed) {
  qm::Rng r(seed);
  std::vector<float> v(n);
  for (auto& x : v) x = float(r.normal());
  return v;
}

// out = in · W + b in double, and Σ|in·W| + |b| per element for the error bound.
void reference(const std::vector<float>& in, const std::vector<float>& W, const float* b, int N,
               int I, int O, std::vector<double>& out, std::vector<double>& magnitude) {
  out.assign(std::size_t(N) * O, 0.0);
  magnitude.assign(std::size_t(N) * O, 0.0);
  for (int n = 0; n < N; ++n)
    for (int o = 0; o < O; ++o) {
      double s = b ? b[o] : 0.0, m = b ? std::fabs(b[o]) : 0.0;
      for (int k = 0; k < I; ++k) {
        const double p = double(in[std::size_t(n) * I + k]) * W[std::size_t(k) * O + o];
        s += p;
        m += std::fabs(p);
      }
      out[std::size_t(n) * O + o] = s;
      magnitude[std::size_t(n) * O + o] = m;
    }
}

}  // namespace

TEST(GemmPacked, MatchesTheExactProductWithinTheFloatErrorBound) {
  const int panel = qm::PackedWeight::panel_width();
  // Rows: every remainder of the row blocks, the action head's 88 and the backbone's 306.
  const int rows[] = {1, 2, 3, 5, 7, 11, 12, 13, 25, 88, 306};
  const int depths[] = {7, 128, 512};
  for (int N : rows)
    for (int I : depths)
      for (int O : {panel, 4 * panel}) {
        const auto in = random(std::size_t(N) * I, 1), W = random(std::size_t(I) * O, 2),
                   b = random(O, 3);
        const qm::PackedWeight pw(W.data(), I, O);
        ASSERT_FALSE(pw.empty());
        std::vector<float> out(std::size_t(N) * O);
        qm::gemm_packed(out.data(), in.data(), pw, b.data(), N);
        std::vector<double> ref, mag;
        reference(in, W, b.data(), N, I, O, ref, mag);
        for (std::size_t i = 0; i < out.size(); ++i)
          ASSERT_LE(std::fabs(out[i] - ref[i]), gamma(I + 1) * mag[i] + 1e-30)
              << "N " << N << " I " << I << " O " << O << " element " << i;
      }
}

TEST(GemmPacked, AccumulatesAndTakesNoBias) {
  const int N = 13, I = 64, O = 2 * qm::PackedWeight::panel_width();
  const auto in = random(std::size_t(N) * I, 4), W = random(std::size_t(I) * O, 5);
  const qm::PackedWeight pw(W.data(), I, O);
  std::vector<float> plain(std::size_t(N) * O), acc(std::size_t(N) * O, 1.5f);
  qm::gemm_packed(plain.data(), in.data(), pw, nullptr, N);
  qm::gemm_packed(acc.data(), in.data(), pw, nullptr, N, /*accumulate=*/true);
  std::vector<double> ref, mag;
  reference(in, W, nullptr, N, I, O, ref, mag);
  for (std::size_t i = 0; i < plain.size(); ++i) {
    EXPECT_LE(std::fabs(plain[i] - ref[i]), gamma(I) * mag[i] + 1e-30);
    // out += product: one more rounding on top of the product's.
    EXPECT_LE(std::fabs(acc[i] - (ref[i] + 1.5)), gamma(I + 1) * (mag[i] + 1.5));
  }
}

TEST(GemmPacked, SameResultOnOneAndTwoThreads) {
  // Each output element is one thread's in-order sum, so threads change nothing, bit for bit.
  const int N = 306, I = 512, O = 4 * qm::PackedWeight::panel_width();
  const auto in = random(std::size_t(N) * I, 6), W = random(std::size_t(I) * O, 7),
             b = random(O, 8);
  const qm::PackedWeight pw(W.data(), I, O);
  std::vector<float> one(std::size_t(N) * O), two(std::size_t(N) * O);
  const int before = qm::threads();
  qm::set_threads(1);
  qm::gemm_packed(one.data(), in.data(), pw, b.data(), N);
  qm::set_threads(2);
  qm::gemm_packed(two.data(), in.data(), pw, b.data(), N);
  qm::set_threads(before);
  EXPECT_EQ(one, two);
}

TEST(GemmPacked, WidthsThatAreNotWholePanelsAreNotPacked) {
  const auto W = random(128 * 7, 9);
  const qm::PackedWeight pw(W.data(), 128, 7);  // the 7-wide action output
  EXPECT_TRUE(pw.empty());
  std::vector<float> in(128), out(7);
  EXPECT_THROW(qm::gemm_packed(out.data(), in.data(), pw, nullptr, 1), std::invalid_argument);
  EXPECT_THROW(qm::PackedWeight(W.data(), 0, 7), std::invalid_argument);
}

// The float attention (SIMD loops) against the double one (Eigen products): the shapes of a
// query (backbone self-attention 51 × 51, action-head self-attention 8 × 8, cross-attention
// 8 × 51 through a memory map), plus odd sizes that leave partial vectors.
TEST(AttentionFloat, MatchesDoubleAtTheModelsShapes) {
  struct Case {
    int B, Tq, Tk;
    bool map;
  };
  for (const Case cs : {Case{6, 51, 51, false}, Case{11, 8, 8, false}, Case{11, 8, 51, true},
                        Case{2, 3, 5, false}, Case{1, 17, 33, false}, Case{3, 1, 1, false}}) {
    const int D = 128, NH = 4, Bm = cs.map ? 6 : cs.B;
    std::vector<int> kv_map(cs.B);
    for (int b = 0; b < cs.B; ++b) kv_map[b] = b < Bm ? b : 0;
    const auto q = random(std::size_t(cs.B) * cs.Tq * D, 10),
               k = random(std::size_t(Bm) * cs.Tk * D, 11),
               v = random(std::size_t(Bm) * cs.Tk * D, 12);
    const std::vector<double> qd(q.begin(), q.end()), kd(k.begin(), k.end()),
        vd(v.begin(), v.end());
    const std::size_t nout = std::size_t(cs.B) * cs.Tq * D,
                      natt = std::size_t(cs.B) * NH * cs.Tq * cs.Tk;
    std::vector<float> out(nout), att(natt), out2(nout), att2(natt, -7.0f);
    std::vector<double> outd(nout), attd(natt);
    qm::AttentionShape s{cs.B, cs.Tq, cs.Tk, D, NH, D, D, D, cs.map ? kv_map.data() : nullptr};
    qm::attention_forward<float>(out.data(), att.data(), q.data(), k.data(), v.data(), s);
    qm::attention_forward<double>(outd.data(), attd.data(), qd.data(), kd.data(), vd.data(), s);
    // Scores are 32-term dot products of unit normals scaled by 1/√32 (|s| of a few units),
    // and probabilities and outputs are convex combinations: float rounding leaves
    // differences of order 1e-6 (measured: 6e-7); 1e-5 is above any ordering of the sums
    // and far below what a wrong key, head or memory sequence gives (order 0.1).
    for (std::size_t i = 0; i < nout; ++i) ASSERT_NEAR(out[i], outd[i], 1e-5) << i;
    for (std::size_t i = 0; i < natt; ++i) ASSERT_NEAR(att[i], attd[i], 1e-5) << i;
    // Without a backward pass the probabilities are not written; the output is the same.
    s.keep_probabilities = false;
    qm::attention_forward<float>(out2.data(), att2.data(), q.data(), k.data(), v.data(), s);
    EXPECT_EQ(out, out2);
    for (float a : att2) ASSERT_EQ(a, -7.0f);
  }
}

// The unpacked form training uses: out (+)= a · B and out += aᵀ · B (a weight gradient).
TEST(Gemm, MatchesTheExactProductPlainAndTransposed) {
  const int panel = qm::PackedWeight::panel_width();
  for (int M : {1, 5, 13, 128})
    for (int K : {3, 64, 700}) {
      const int n = 2 * panel;
      const auto a = random(std::size_t(M) * K, 20), B = random(std::size_t(K) * n, 21);
      std::vector<double> ref, mag;
      reference(a, B, nullptr, M, K, n, ref, mag);
      std::vector<float> plain(std::size_t(M) * n);
      qm::gemm(plain.data(), a.data(), false, B.data(), M, K, n, nullptr, false);
      // The same a stored transposed, [K, M], into an output that already holds 0.5.
      std::vector<float> at(a.size()), acc(std::size_t(M) * n, 0.5f);
      for (int r = 0; r < M; ++r)
        for (int k = 0; k < K; ++k) at[std::size_t(k) * M + r] = a[std::size_t(r) * K + k];
      qm::gemm(acc.data(), at.data(), true, B.data(), M, K, n, nullptr, true);
      for (std::size_t i = 0; i < plain.size(); ++i) {
        ASSERT_LE(std::fabs(plain[i] - ref[i]), gamma(K) * mag[i] + 1e-30) << M << " " << K;
        ASSERT_LE(std::fabs(acc[i] - (ref[i] + 0.5)), gamma(K + 1) * (mag[i] + 0.5))
            << M << " " << K;
      }
    }
  std::vector<float> x(8);
  EXPECT_FALSE(qm::gemm_takes(7));
  EXPECT_THROW(qm::gemm(x.data(), x.data(), false, x.data(), 1, 1, 7, nullptr, false),
               std::invalid_argument);
}
