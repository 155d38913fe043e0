// Layer forward/backward pairs over Eigen maps (see layers.hpp for the contracts).
#include "model/eigen.hpp"
//
#include "model/layers.hpp"

#include "model/aligned.hpp"
#include "model/gemm.hpp"
#include "model/simd.hpp"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <type_traits>
#include <vector>

namespace qualm::model {

namespace {
std::atomic<int> g_threads{0};
}

void set_threads(int n) {
  n = n < 1 ? 1 : n;
  g_threads.store(n);
  Eigen::setNbThreads(n);
}

int threads() {
  int t = g_threads.load();
  if (t <= 0) {
    const char* e = std::getenv("QUALM_MODEL_THREADS");
    set_threads(e ? std::atoi(e) : 1);
    t = g_threads.load();
  }
  return t;
}

using detail::CMapR;
using detail::CMapV;
using detail::CStrideMap;
using detail::MapR;
using detail::MapV;
using detail::MatR;
using detail::StrideMap;

// ---- linear ------------------------------------------------------------------------------
// In float, products whose width the kernel of model/gemm.hpp takes go there: it runs at
// about 1.4 times Eigen's speed on this model's shapes and writes each output once
// (Eigen zeroes the output, then adds). Double (the gradient checks) stays with Eigen.
template <class T>
void linear_forward(T* out, const T* in, const T* W, const T* b, int N, int I, int O) {
  if constexpr (std::is_same_v<T, float>) {
    if (gemm_takes(O)) return gemm(out, in, false, W, N, I, O, b, false);
  }
  MapR<T> y(out, N, O);
  y.noalias() = CMapR<T>(in, N, I) * CMapR<T>(W, I, O);
  if (b) y.rowwise() += CMapV<T>(b, O);
}

template <class T>
void linear_backward(T* din, T* dW, T* db, const T* dout, const T* in, const T* W, int N, int I,
                     int O) {
  CMapR<T> dy(dout, N, O);
  if constexpr (std::is_same_v<T, float>) {
    if (din && gemm_takes(I)) {
      // din += dy · Wᵀ against a transposed copy of W (I·O values, against N·I·O
      // multiply-adds): the kernel reads its right operand by rows.
      static thread_local AlignedVector<float> wt;
      wt.resize(std::size_t(I) * O);
      MapR<float>(wt.data(), O, I) = CMapR<float>(W, I, O).transpose();
      gemm(din, dout, false, wt.data(), N, O, I, nullptr, true);
      din = nullptr;
    }
    if (dW && gemm_takes(O)) {
      gemm(dW, in, true, dout, I, N, O, nullptr, true);  // dW += inᵀ · dy
      dW = nullptr;
    }
  }
  if (din) MapR<T>(din, N, I).noalias() += dy * CMapR<T>(W, I, O).transpose();
  if (dW) MapR<T>(dW, I, O).noalias() += CMapR<T>(in, N, I).transpose() * dy;
  if (db) MapV<T>(db, O) += dy.colwise().sum();
}

// ---- LayerNorm ---------------------------------------------------------------------------
template <class T>
void layernorm_forward(T* out, T* mean, T* rstd, const T* in, const T* gamma, const T* beta, int N,
                       int D) {
  const T eps = T(1e-5);
  CMapV<T> g(gamma, D), be(beta, D);
  for (int n = 0; n < N; ++n) {
    CMapV<T> x(in + std::int64_t(n) * D, D);
    const T m = x.mean();
    const T var = (x.array() - m).square().mean();
    const T r = T(1) / std::sqrt(var + eps);
    MapV<T>(out + std::int64_t(n) * D, D) = ((x.array() - m) * r * g.array() + be.array()).matrix();
    mean[n] = m;
    rstd[n] = r;
  }
}

template <class T>
void layernorm_backward(T* din, T* dgamma, T* dbeta, const T* dout, const T* in, const T* mean,
                        const T* rstd, const T* gamma, int N, int D) {
  CMapV<T> g(gamma, D);
  for (int n = 0; n < N; ++n) {
    CMapV<T> x(in + std::int64_t(n) * D, D);
    CMapV<T> dy(dout + std::int64_t(n) * D, D);
    const auto norm = ((x.array() - mean[n]) * rstd[n]).eval();
    const auto dnorm = (dy.array() * g.array()).eval();
    if (dbeta) MapV<T>(dbeta, D).array() += dy.array();
    if (dgamma) MapV<T>(dgamma, D).array() += norm * dy.array();
    if (din) {
      const T dnorm_mean = dnorm.mean();
      const T dnorm_norm_mean = (dnorm * norm).mean();
      MapV<T>(din + std::int64_t(n) * D, D).array() +=
          (dnorm - dnorm_mean - norm * dnorm_norm_mean) * rstd[n];
    }
  }
}

// ---- GELU (tanh approximation, as GPT-2 and llm.c) ----------------------------------------
template <class T>
void gelu_forward(T* out, const T* in, std::int64_t n) {
  const T s = T(0.7978845608028654);  // sqrt(2/pi)
  Eigen::Map<const Eigen::Array<T, Eigen::Dynamic, 1>> x(in, n);
  Eigen::Map<Eigen::Array<T, Eigen::Dynamic, 1>> y(out, n);
  y = T(0.5) * x * (T(1) + (s * (x + T(0.044715) * x.cube())).tanh());
}

template <class T>
void gelu_backward(T* din, const T* in, const T* dout, std::int64_t n) {
  const T s = T(0.7978845608028654);
  Eigen::Map<const Eigen::Array<T, Eigen::Dynamic, 1>> x(in, n), dy(dout, n);
  Eigen::Map<Eigen::Array<T, Eigen::Dynamic, 1>> dx(din, n);
  const auto th = (s * (x + T(0.044715) * x.cube())).tanh().eval();
  const auto sech2 = (T(1) - th.square()).eval();
  dx +=
      dy * (T(0.5) * (T(1) + th) + T(0.5) * x * sech2 * s * (T(1) + T(3 * 0.044715) * x.square()));
}

// ---- attention ---------------------------------------------------------------------------
namespace {

// The float attention: loops written out with SIMD vectors rather than Eigen products. A
// query's attention products are tiny (8 × 32 · 32 × 8 per head in the action head's
// self-attention, 880 of them per query), and Eigen sends each through its blocked GEMM
// (packing, blocking heuristics), which cost more than the arithmetic.
//
// Work is one head of one group: the query sequences that attend to the same memory
// sequence (kv_map; in a query the nominal chunk and the K sampled chunks all read the
// nominal memory), their rows stacked. The scores are computed transposed, st [Tk, Rp]
// (R rows rounded up to whole vectors): a vector holds QL query rows, so for each key the
// depth loop broadcasts one key element against the transposed queries qt [hd, Rp], and
// the softmax over the keys is elementwise across vectors (no horizontal sums). Only the
// queries are transposed, never the keys (in the cross-attention 8 queries per chunk meet
// 51 keys). An output row is NV = hd / kLanes vectors summed over the value rows.
struct HeadGroup {
  const float* q;           // query row 0 of sequence 0, this head's columns
  std::int64_t q_seq, ldq;  // stride between sequences, between rows
  float* o;                 // output, alike
  std::int64_t o_seq, ldo;
  float* att;  // probabilities [Tq, Tk] of sequence 0 at this head, or null
  std::int64_t att_seq;
  const int* seqs;  // the group's query sequences
  int n_seqs, Tq;
  const float *k, *v;  // the memory sequence's keys and values, this head's columns
  std::int64_t ldk, ldv;
  int Tk;
  int rows() const { return n_seqs * Tq; }
  const float* q_row(int r) const { return q + seqs[r / Tq] * q_seq + (r % Tq) * ldq; }
  float* o_row(int r) const { return o + seqs[r / Tq] * o_seq + (r % Tq) * ldo; }
  float* att_row(int r) const { return att + seqs[r / Tq] * att_seq + (r % Tq) * Tk; }
};

// Output rows [r0, r0 + R) of a group: o[r] = Σ_j p[j, r] · V[j] (NV vectors each).
template <int NV, int R>
void output_rows(const HeadGroup& g, const float* st, int Rp, int r0) {
  using simd::kLanes;
  using simd::Vec;
  Vec acc[R][NV] = {};
  for (int j = 0; j < g.Tk; ++j) {
    const float* vr = g.v + j * g.ldv;
    const float* pj = st + std::size_t(j) * Rp + r0;
    Vec v[NV];
#pragma GCC unroll 8
    for (int u = 0; u < NV; ++u) v[u] = simd::load(vr + u * kLanes);
#pragma GCC unroll 4
    for (int r = 0; r < R; ++r)
#pragma GCC unroll 8
      for (int u = 0; u < NV; ++u) acc[r][u] += pj[r] * v[u];
  }
#pragma GCC unroll 4
  for (int r = 0; r < R; ++r) {
    float* o = g.o_row(r0 + r);
#pragma GCC unroll 8
    for (int u = 0; u < NV; ++u) simd::store(o + u * kLanes, acc[r][u]);
  }
}

template <int NV, int QL>
void attention_group_f32(const HeadGroup& g, float* scratch, float scale) {
  using simd::kLanes;
  using Vec = typename simd::VecOf<QL>::type;
  constexpr int hd = NV * kLanes;
  const int R = g.rows(), Tk = g.Tk;
  const int Rp = (R + QL - 1) / QL * QL;
  float* qt = scratch;                         // [hd, Rp]
  float* st = scratch + std::size_t(hd) * Rp;  // [Tk, Rp]
  for (int r = 0; r < Rp; ++r) {
    const float* qr = r < R ? g.q_row(r) : nullptr;
    for (int e = 0; e < hd; ++e) qt[std::size_t(e) * Rp + r] = qr ? qr[e] * scale : 0.0f;
  }
  // Scores, four keys at a time: four independent accumulators hide the FMA latency and
  // share each load of the transposed queries.
  for (int i0 = 0; i0 < Rp; i0 += QL) {
    Vec mx = simd::load<Vec>(st);  // overwritten below before it is read (Tk ≥ 1)
    int j = 0;
    for (; j + 4 <= Tk; j += 4) {
      const float* k0 = g.k + j * g.ldk;
      const float *k1 = k0 + g.ldk, *k2 = k1 + g.ldk, *k3 = k2 + g.ldk;
      Vec a0{}, a1{}, a2{}, a3{};
#pragma GCC unroll 32
      for (int e = 0; e < hd; ++e) {
        const Vec qe = simd::load<Vec>(qt + std::size_t(e) * Rp + i0);
        a0 += k0[e] * qe, a1 += k1[e] * qe, a2 += k2[e] * qe, a3 += k3[e] * qe;
      }
      simd::store<Vec>(st + std::size_t(j) * Rp + i0, a0);
      simd::store<Vec>(st + std::size_t(j + 1) * Rp + i0, a1);
      simd::store<Vec>(st + std::size_t(j + 2) * Rp + i0, a2);
      simd::store<Vec>(st + std::size_t(j + 3) * Rp + i0, a3);
      const Vec m01 = a0 > a1 ? a0 : a1, m23 = a2 > a3 ? a2 : a3, m = m01 > m23 ? m01 : m23;
      mx = j ? (m > mx ? m : mx) : m;
    }
    for (; j < Tk; ++j) {
      const float* kj = g.k + j * g.ldk;
      Vec acc{};
      for (int e = 0; e < hd; ++e) acc += kj[e] * simd::load<Vec>(qt + std::size_t(e) * Rp + i0);
      simd::store<Vec>(st + std::size_t(j) * Rp + i0, acc);
      mx = j ? (acc > mx ? acc : mx) : acc;
    }
    for (j = 0; j < Tk; ++j) {
      float* sj = st + std::size_t(j) * Rp + i0;
      simd::store<Vec>(sj, simd::load<Vec>(sj) - mx);
    }
  }
  Eigen::Map<Eigen::ArrayXf> all(st, std::int64_t(Tk) * Rp);
  all = all.exp();  // vectorised over the whole block
  for (int i0 = 0; i0 < Rp; i0 += QL) {
    Vec sum{};
    for (int j = 0; j < Tk; ++j) sum += simd::load<Vec>(st + std::size_t(j) * Rp + i0);
    const Vec inv = 1.0f / sum;
    for (int j = 0; j < Tk; ++j) {
      float* sj = st + std::size_t(j) * Rp + i0;
      simd::store<Vec>(sj, simd::load<Vec>(sj) * inv);
    }
  }
  // Output rows, four at a time (independent accumulators again; each value row is loaded
  // once for the four).
  int r = 0;
  for (; r + 4 <= R; r += 4) output_rows<NV, 4>(g, st, Rp, r);
  for (; r < R; ++r) output_rows<NV, 1>(g, st, Rp, r);
  if (g.att)
    for (r = 0; r < R; ++r) {
      float* p = g.att_row(r);
      for (int j = 0; j < Tk; ++j) p[j] = st[std::size_t(j) * Rp + r];
    }
}

using AttentionGroup = void (*)(const HeadGroup&, float*, float);

// The kernel for head width hd, with query vectors of full width, or of half width when
// a group's rows fit in half a vector (the action head's self-attention, 8 rows, under
// AVX-512): lanes beyond the rows are padding that would cost as much as the rows.
template <int QL>
AttentionGroup attention_group_with(int hd) {
  if (hd % simd::kLanes) return nullptr;
  switch (hd / simd::kLanes) {
    case 1:
      return attention_group_f32<1, QL>;
    case 2:
      return attention_group_f32<2, QL>;
    case 4:
      return attention_group_f32<4, QL>;
    case 8:
      return attention_group_f32<8, QL>;
    default:
      return nullptr;
  }
}

bool half_lanes(int rows) { return simd::kLanes >= 8 && rows <= simd::kLanes / 2; }

AttentionGroup attention_group_for(int hd, int rows) {
  if constexpr (simd::kLanes >= 8)
    if (half_lanes(rows)) return attention_group_with<simd::kLanes / 2>(hd);
  return attention_group_with<simd::kLanes>(hd);
}

// Float attention over groups of query sequences sharing a memory sequence; false when the
// head width is not whole vectors (the caller then uses Eigen).
bool attention_forward_f32(float* out, float* att, const float* q, const float* k, const float* v,
                           const AttentionShape& s) {
  const int hd = s.D / s.NH;
  if (!attention_group_with<simd::kLanes>(hd)) return false;
  const int ldq = s.ldq ? s.ldq : s.D, ldk = s.ldk ? s.ldk : s.D, ldv = s.ldv ? s.ldv : s.D;
  const float scale = 1.0f / std::sqrt(float(hd));
  // Sequences ordered by memory; groups are runs of one memory.
  std::vector<int> order(s.B), start;
  for (int b = 0; b < s.B; ++b) order[b] = b;
  if (s.kv_map)
    std::stable_sort(order.begin(), order.end(),
                     [&](int x, int y) { return s.kv_map[x] < s.kv_map[y]; });
  for (int i = 0; i < s.B; ++i)
    if (i == 0 || !s.kv_map || s.kv_map[order[i]] != s.kv_map[order[i - 1]]) start.push_back(i);
  start.push_back(s.B);
  const int groups = int(start.size()) - 1, work = groups * s.NH;
  int max_rows = 0;
  for (int g = 0; g < groups; ++g) max_rows = std::max(max_rows, (start[g + 1] - start[g]) * s.Tq);
  const std::size_t scratch_size = std::size_t(hd + s.Tk) * (max_rows + simd::kLanes);
#pragma omp parallel num_threads(threads()) if (std::int64_t(s.B) * s.NH * s.Tq * s.Tk * hd > 65536)
  {
    AlignedVector<float> scratch(scratch_size);
#pragma omp for schedule(static)
    for (int w = 0; w < work; ++w) {
      const int g = w / s.NH, h = w % s.NH;
      const int* seqs = order.data() + start[g];
      const int n = start[g + 1] - start[g];
      const int m = s.kv_map ? s.kv_map[seqs[0]] : seqs[0];
      const HeadGroup hg{q + h * hd,
                         std::int64_t(s.Tq) * ldq,
                         ldq,
                         out + h * hd,
                         std::int64_t(s.Tq) * s.D,
                         s.D,
                         s.keep_probabilities ? att + std::int64_t(h) * s.Tq * s.Tk : nullptr,
                         std::int64_t(s.NH) * s.Tq * s.Tk,
                         seqs,
                         n,
                         s.Tq,
                         k + std::int64_t(m) * s.Tk * ldk + h * hd,
                         v + std::int64_t(m) * s.Tk * ldv + h * hd,
                         ldk,
                         ldv,
                         s.Tk};
      attention_group_for(hd, hg.rows())(hg, scratch.data(), scale);
    }
  }
  return true;
}

}  // namespace

template <class T>
void attention_forward(T* out, T* att, const T* q, const T* k, const T* v,
                       const AttentionShape& s) {
  const int hd = s.D / s.NH;
  const int ldq = s.ldq ? s.ldq : s.D, ldk = s.ldk ? s.ldk : s.D, ldv = s.ldv ? s.ldv : s.D;
  const T scale = T(1) / std::sqrt(T(hd));
  const int pairs = s.B * s.NH;
  if constexpr (std::is_same_v<T, float>) {
    if (attention_forward_f32(out, att, q, k, v, s)) return;
  }
#pragma omp parallel for schedule(static) \
    num_threads(threads()) if (std::int64_t(pairs) * s.Tq * s.Tk * hd > 65536)
  for (int bh = 0; bh < pairs; ++bh) {
    const int b = bh / s.NH, h = bh % s.NH;
    const int m = s.kv_map ? s.kv_map[b] : b;
    CStrideMap<T> Q(q + std::int64_t(b) * s.Tq * ldq + h * hd, s.Tq, hd, Eigen::OuterStride<>(ldq));
    CStrideMap<T> K(k + std::int64_t(m) * s.Tk * ldk + h * hd, s.Tk, hd, Eigen::OuterStride<>(ldk));
    CStrideMap<T> V(v + std::int64_t(m) * s.Tk * ldv + h * hd, s.Tk, hd, Eigen::OuterStride<>(ldv));
    MapR<T> P(att + std::int64_t(bh) * s.Tq * s.Tk, s.Tq, s.Tk);
    P.noalias() = (Q * K.transpose()) * scale;
    for (int i = 0; i < s.Tq; ++i) {
      auto row = P.row(i).array();
      row = (row - row.maxCoeff()).exp();
      row /= row.sum();
    }
    StrideMap<T> O(out + std::int64_t(b) * s.Tq * s.D + h * hd, s.Tq, hd,
                   Eigen::OuterStride<>(s.D));
    O.noalias() = P * V;
  }
}

template <class T>
void attention_backward(T* dq, T* dk, T* dv, const T* dout, const T* att, const T* q, const T* k,
                        const T* v, const AttentionShape& s) {
  const int hd = s.D / s.NH;
  const int ldq = s.ldq ? s.ldq : s.D, ldk = s.ldk ? s.ldk : s.D, ldv = s.ldv ? s.ldv : s.D;
  const T scale = T(1) / std::sqrt(T(hd));
  // Heads write disjoint column slices of dq/dk/dv, so they run in parallel; batch
  // elements may share a memory sequence (kv_map) and therefore run in order.
#pragma omp parallel for schedule(static) \
    num_threads(threads()) if (std::int64_t(s.B) * s.Tq * s.Tk * s.D > 65536)
  for (int h = 0; h < s.NH; ++h) {
    MatR<T> dP(s.Tq, s.Tk);
    for (int b = 0; b < s.B; ++b) {
      const int m = s.kv_map ? s.kv_map[b] : b;
      const int bh = b * s.NH + h;
      CStrideMap<T> Q(q + std::int64_t(b) * s.Tq * ldq + h * hd, s.Tq, hd,
                      Eigen::OuterStride<>(ldq));
      CStrideMap<T> K(k + std::int64_t(m) * s.Tk * ldk + h * hd, s.Tk, hd,
                      Eigen::OuterStride<>(ldk));
      CStrideMap<T> V(v + std::int64_t(m) * s.Tk * ldv + h * hd, s.Tk, hd,
                      Eigen::OuterStride<>(ldv));
      CMapR<T> P(att + std::int64_t(bh) * s.Tq * s.Tk, s.Tq, s.Tk);
      CStrideMap<T> dO(dout + std::int64_t(b) * s.Tq * s.D + h * hd, s.Tq, hd,
                       Eigen::OuterStride<>(s.D));
      dP.noalias() = dO * V.transpose();
      if (dv) {
        StrideMap<T> dV(dv + std::int64_t(m) * s.Tk * ldv + h * hd, s.Tk, hd,
                        Eigen::OuterStride<>(ldv));
        dV.noalias() += P.transpose() * dO;
      }
      // softmax backward: dS = P ⊙ (dP − rowsum(dP ⊙ P))
      for (int i = 0; i < s.Tq; ++i) {
        const T dot = (dP.row(i).array() * P.row(i).array()).sum();
        dP.row(i).array() = P.row(i).array() * (dP.row(i).array() - dot) * scale;
      }
      if (dq) {
        StrideMap<T> dQ(dq + std::int64_t(b) * s.Tq * ldq + h * hd, s.Tq, hd,
                        Eigen::OuterStride<>(ldq));
        dQ.noalias() += dP * K;
      }
      if (dk) {
        StrideMap<T> dK(dk + std::int64_t(m) * s.Tk * ldk + h * hd, s.Tk, hd,
                        Eigen::OuterStride<>(ldk));
        dK.noalias() += dP.transpose() * Q;
      }
    }
  }
}

// ---- embeddings and positions ------------------------------------------------------------
template <class T>
void embedding_forward(T* out, const std::int32_t* ids, const T* table, int N, int D) {
  for (int n = 0; n < N; ++n)
    std::memcpy(out + std::int64_t(n) * D, table + std::int64_t(ids[n]) * D, sizeof(T) * D);
}

template <class T>
void embedding_backward(T* dtable, const std::int32_t* ids, const T* dout, int N, int D) {
  for (int n = 0; n < N; ++n)
    MapV<T>(dtable + std::int64_t(ids[n]) * D, D) += CMapV<T>(dout + std::int64_t(n) * D, D);
}

template <class T>
void positions_forward(T* x, const T* pos, int B, int Tn, int D) {
  CMapR<T> P(pos, Tn, D);
  for (int b = 0; b < B; ++b) MapR<T>(x + std::int64_t(b) * Tn * D, Tn, D) += P;
}

template <class T>
void positions_backward(T* dpos, const T* dx, int B, int Tn, int D) {
  MapR<T> dP(dpos, Tn, D);
  for (int b = 0; b < B; ++b) dP += CMapR<T>(dx + std::int64_t(b) * Tn * D, Tn, D);
}

// ---- patch embedding ---------------------------------------------------------------------
template <class T>
void patchify(T* patches, const std::uint8_t* image, int H, int W, int p) {
  const int pw = W / p, ph = H / p, pd = p * p * 3;
  for (int py = 0; py < ph; ++py)
    for (int px = 0; px < pw; ++px) {
      T* dst = patches + std::int64_t(py * pw + px) * pd;
      for (int y = 0; y < p; ++y) {
        const std::uint8_t* src = image + (std::int64_t(py * p + y) * W + px * p) * 3;
        for (int i = 0; i < p * 3; ++i) *dst++ = T(src[i]) * T(2.0 / 255.0) - T(1);
      }
    }
}

template <class T>
void patch_embed_forward(T* out, const T* patches, const T* W, const T* b, int N, int patch_dim,
                         int D) {
  linear_forward(out, patches, W, b, N, patch_dim, D);
}

template <class T>
void patch_embed_backward(T* dW, T* db, const T* dout, const T* patches, int N, int patch_dim,
                          int D) {
  linear_backward<T>(nullptr, dW, db, dout, patches, nullptr, N, patch_dim, D);
}

// ---- MLP ---------------------------------------------------------------------------------
template <class T>
void mlp_forward(T* out, T* h, T* g, const T* in, const MlpParams<T>& p, int N, int D, int F) {
  linear_forward(h, in, p.w1, p.b1, N, D, F);
  gelu_forward(g, h, std::int64_t(N) * F);
  linear_forward(out, g, p.w2, p.b2, N, F, D);
}

template <class T>
void mlp_backward(T* din, const MlpGrads<T>& dp, const T* dout, const T* in, const T* h, const T* g,
                  const MlpParams<T>& p, T* dscratch, int N, int D, int F) {
  const std::int64_t n = std::int64_t(N) * F;
  std::memset(dscratch, 0, sizeof(T) * n);
  linear_backward(dscratch, dp.w2, dp.b2, dout, g, p.w2, N, F, D);  // dscratch = dg
  // dh = gelu'(h) ⊙ dg, in place (gelu_backward accumulates, this overwrites).
  {
    const T s = T(0.7978845608028654);
    Eigen::Map<const Eigen::Array<T, Eigen::Dynamic, 1>> x(h, n);
    Eigen::Map<Eigen::Array<T, Eigen::Dynamic, 1>> d(dscratch, n);
    const auto th = (s * (x + T(0.044715) * x.cube())).tanh();
    d *= T(0.5) * (T(1) + th) +
         T(0.5) * x * (T(1) - th.square()) * s * (T(1) + T(3 * 0.044715) * x.square());
  }
  linear_backward(din, dp.w1, dp.b1, dscratch, in, p.w1, N, D, F);
}

// ---- 2-D convolution ----------------------------------------------------------------------
namespace {
// Visits every (output pixel, kernel tap) pair whose input pixel is inside the image:
// f(col row, col column of tap channel 0, input offset of channel 0).
template <class F>
void for_each_tap(const ConvShape& s, F&& f) {
  const int Ho = s.Ho(), Wo = s.Wo();
  for (int n = 0; n < s.N; ++n)
    for (int oy = 0; oy < Ho; ++oy)
      for (int ox = 0; ox < Wo; ++ox) {
        const std::int64_t row = (std::int64_t(n) * Ho + oy) * Wo + ox;
        for (int ky = 0; ky < s.k; ++ky) {
          const int y = oy * s.stride - s.pad + ky;
          if (y < 0 || y >= s.H) continue;
          for (int kx = 0; kx < s.k; ++kx) {
            const int x = ox * s.stride - s.pad + kx;
            if (x < 0 || x >= s.W) continue;
            f(row, (ky * s.k + kx) * s.Cin, ((std::int64_t(n) * s.H + y) * s.W + x) * s.Cin);
          }
        }
      }
}
}  // namespace

template <class T>
void conv2d_forward(T* out, T* col, const T* in, const T* W, const T* b, const ConvShape& s) {
  const int rows = s.rows(), pc = s.patch();
  std::memset(col, 0, sizeof(T) * std::size_t(rows) * pc);  // the padding taps stay 0
  for_each_tap(s, [&](std::int64_t row, int c0, std::int64_t i0) {
    std::memcpy(col + row * pc + c0, in + i0, sizeof(T) * s.Cin);
  });
  linear_forward(out, col, W, b, rows, pc, s.Cout);
}

template <class T>
void conv2d_backward(T* din, T* dW, T* db, T* dcol, const T* dout, const T* col, const T* W,
                     const ConvShape& s) {
  const int rows = s.rows(), pc = s.patch();
  if (din) std::memset(dcol, 0, sizeof(T) * std::size_t(rows) * pc);
  linear_backward<T>(din ? dcol : nullptr, dW, db, dout, col, W, rows, pc, s.Cout);
  if (!din) return;
  for_each_tap(s, [&](std::int64_t row, int c0, std::int64_t i0) {
    const T* src = dcol + row * pc + c0;
    for (int c = 0; c < s.Cin; ++c) din[i0 + c] += src[c];
  });
}

// ---- spatial softmax ----------------------------------------------------------------------
namespace {
template <class T>
T pixel_centre(int i, int n) {
  return T(2 * i + 1) / T(n) - T(1);
}
// Per-channel row vectors on the stack (C <= kMaxKeypoints, ModelConfig::validate), so
// queries stay allocation-free.
template <class T>
using ChannelRow = Eigen::Matrix<T, 1, Eigen::Dynamic, Eigen::RowMajor, 1, kMaxKeypoints>;

// E[x], E[y] per channel of one image's probabilities p [H·W, C].
template <class T>
void expected_position(ChannelRow<T>& ex, ChannelRow<T>& ey, const CMapR<T>& p, int H, int W) {
  const int C = int(p.cols());
  ex.setZero(C);
  ey.setZero(C);
  for (int i = 0; i < H * W; ++i) {
    ex += pixel_centre<T>(i % W, W) * p.row(i);
    ey += pixel_centre<T>(i / W, H) * p.row(i);
  }
}
}  // namespace

template <class T>
void spatial_softmax_forward(T* out, T* prob, const T* in, int N, int H, int W, int C) {
  const int HW = H * W;
  ChannelRow<T> m(C), sum(C), ex(C), ey(C);
  for (int n = 0; n < N; ++n) {
    CMapR<T> z(in + std::int64_t(n) * HW * C, HW, C);
    MapR<T> p(prob + std::int64_t(n) * HW * C, HW, C);
    m = z.colwise().maxCoeff();  // shift for exp's range; softmax is shift-invariant
    p = (z.rowwise() - m).array().exp().matrix();
    sum = p.colwise().sum();
    p.array().rowwise() /= sum.array();
    expected_position(ex, ey, CMapR<T>(p.data(), HW, C), H, W);
    T* o = out + std::int64_t(n) * 2 * C;
    for (int c = 0; c < C; ++c) {
      o[2 * c] = ex[c];
      o[2 * c + 1] = ey[c];
    }
  }
}

template <class T>
void spatial_softmax_backward(T* din, const T* dout, const T* prob, int N, int H, int W, int C) {
  // d out_x / d z_i = p_i (x_i − E[x]), d out_y / d z_i = p_i (y_i − E[y]).
  const int HW = H * W;
  ChannelRow<T> ex(C), ey(C), gx(C), gy(C);
  for (int n = 0; n < N; ++n) {
    CMapR<T> p(prob + std::int64_t(n) * HW * C, HW, C);
    MapR<T> dz(din + std::int64_t(n) * HW * C, HW, C);
    expected_position(ex, ey, p, H, W);
    const T* o = dout + std::int64_t(n) * 2 * C;
    for (int c = 0; c < C; ++c) {
      gx[c] = o[2 * c];
      gy[c] = o[2 * c + 1];
    }
    for (int i = 0; i < HW; ++i) {
      const T x = pixel_centre<T>(i % W, W), y = pixel_centre<T>(i / W, H);
      dz.row(i).array() +=
          p.row(i).array() * (gx.array() * (x - ex.array()) + gy.array() * (y - ey.array()));
    }
  }
}

#define QUALM_INSTANTIATE(T)                                                                       \
  template void linear_forward<T>(T*, const T*, const T*, const T*, int, int, int);                \
  template void linear_backward<T>(T*, T*, T*, const T*, const T*, const T*, int, int, int);       \
  template void layernorm_forward<T>(T*, T*, T*, const T*, const T*, const T*, int, int);          \
  template void layernorm_backward<T>(T*, T*, T*, const T*, const T*, const T*, const T*,          \
                                      const T*, int, int);                                         \
  template void gelu_forward<T>(T*, const T*, std::int64_t);                                       \
  template void gelu_backward<T>(T*, const T*, const T*, std::int64_t);                            \
  template void attention_forward<T>(T*, T*, const T*, const T*, const T*, const AttentionShape&); \
  template void attention_backward<T>(T*, T*, T*, const T*, const T*, const T*, const T*,          \
                                      const T*, const AttentionShape&);                            \
  template void embedding_forward<T>(T*, const std::int32_t*, const T*, int, int);                 \
  template void embedding_backward<T>(T*, const std::int32_t*, const T*, int, int);                \
  template void positions_forward<T>(T*, const T*, int, int, int);                                 \
  template void positions_backward<T>(T*, const T*, int, int, int);                                \
  template void patchify<T>(T*, const std::uint8_t*, int, int, int);                               \
  template void patch_embed_forward<T>(T*, const T*, const T*, const T*, int, int, int);           \
  template void patch_embed_backward<T>(T*, T*, const T*, const T*, int, int, int);                \
  template void conv2d_forward<T>(T*, T*, const T*, const T*, const T*, const ConvShape&);         \
  template void conv2d_backward<T>(T*, T*, T*, T*, const T*, const T*, const T*,                   \
                                   const ConvShape&);                                              \
  template void spatial_softmax_forward<T>(T*, T*, const T*, int, int, int, int);                  \
  template void spatial_softmax_backward<T>(T*, const T*, const T*, int, int, int, int);           \
  template void mlp_forward<T>(T*, T*, T*, const T*, const MlpParams<T>&, int, int, int);          \
  template void mlp_backward<T>(T*, const MlpGrads<T>&, const T*, const T*, const T*, const T*,    \
                                const MlpParams<T>&, T*, int, int, int);

QUALM_INSTANTIATE(float)
QUALM_INSTANTIATE(double)

}  // namespace qualm::model
