// The float products of gemm.hpp, packed or not: one register-blocked kernel of kRows
// output rows × one panel (two vectors) of columns, broadcasting one element of the left
// operand per row and depth against the panel's row.
#include "model/gemm.hpp"

#include "model/layers.hpp"
#include "model/simd.hpp"

#include <cstdint>
#include <cstring>
#include <stdexcept>
#ifdef _OPENMP
#include <omp.h>
#endif

namespace qualm::model {

namespace {

using simd::kLanes;
using simd::load;
using simd::store;
using simd::Vec;

// Rows per block from the registers the instruction set has: rows × 2 accumulators + 2
// panel vectors + 1 broadcast must fit, so nothing spills inside the depth loop.
constexpr int kRows = simd::kRegisters == 32 ? 12 : 6;
constexpr int kPanel = 2 * kLanes;

// The operands of one product: A [M, K] (row-major, row stride lda; or stored transposed,
// A(r, k) = a[k·lda + r]) and B [K, n] given as panels of kPanel columns, panel p at
// b + p·panel_stride with row stride ldb.
struct Operands {
  const float* a;
  std::int64_t lda;
  bool transpose_a;
  const float* b;
  std::int64_t ldb, panel_stride;
  int K;
};

// out[R, kPanel] (row stride ldo) = A[rows r0.., :] · panel + bias (or += with accumulate).
template <int R, bool TA>
void block(float* out, std::int64_t ldo, const Operands& op, int r0, const float* panel,
           const float* bias, bool accumulate) {
  Vec c0[R], c1[R];
#pragma GCC unroll 16
  for (int r = 0; r < R; ++r) c0[r] = c1[r] = Vec{};
  const float* a = TA ? op.a + r0 : op.a + r0 * op.lda;
  for (int k = 0; k < op.K; ++k) {
    const Vec b0 = load(panel + k * op.ldb);
    const Vec b1 = load(panel + k * op.ldb + kLanes);
#pragma GCC unroll 16
    for (int r = 0; r < R; ++r) {
      const float x = TA ? a[k * op.lda + r] : a[r * op.lda + k];
      c0[r] += x * b0;
      c1[r] += x * b1;
    }
  }
  const Vec bias0 = bias ? load(bias) : Vec{}, bias1 = bias ? load(bias + kLanes) : Vec{};
#pragma GCC unroll 16
  for (int r = 0; r < R; ++r) {
    float* o = out + r * ldo;
    Vec v0 = c0[r] + bias0, v1 = c1[r] + bias1;
    if (accumulate) v0 += load(o), v1 += load(o + kLanes);
    store(o, v0);
    store(o + kLanes, v1);
  }
}

template <int R, bool TA>
void tail_block(int rows, float* out, std::int64_t ldo, const Operands& op, int r0,
                const float* panel, const float* bias, bool accumulate) {
  if constexpr (R > 0) {
    if (rows == R) return block<R, TA>(out, ldo, op, r0, panel, bias, accumulate);
    tail_block<R - 1, TA>(rows, out, ldo, op, r0, panel, bias, accumulate);
  }
}

// All M rows against panel p.
template <bool TA>
void panel_product(float* out, std::int64_t ldo, const Operands& op, int M, int p, const float* b,
                   bool accumulate) {
  const float* panel = op.b + p * op.panel_stride;
  const float* bias = b ? b + std::size_t(p) * kPanel : nullptr;
  float* o = out + std::size_t(p) * kPanel;
  int r = 0;
  for (; r + kRows <= M; r += kRows)
    block<kRows, TA>(o + r * ldo, ldo, op, r, panel, bias, accumulate);
  if (r < M) tail_block<kRows - 1, TA>(M - r, o + r * ldo, ldo, op, r, panel, bias, accumulate);
}

// Panels in parallel on threads() threads where that gains: outside a parallel region (a
// query's halves and a training step's shards already use the cores) and for products of
// a few hundred thousand multiply-adds or more.
void run(float* out, std::int64_t ldo, const Operands& op, int M, int n, const float* b,
         bool accumulate) {
  const int panels = n / kPanel;
  int nt = 1;
#ifdef _OPENMP
  if (!omp_in_parallel() && std::int64_t(M) * op.K * n >= (1 << 19)) nt = threads();
#endif
  if (nt > panels) nt = panels;
#pragma omp parallel for schedule(static) num_threads(nt) if (nt > 1)
  for (int p = 0; p < panels; ++p) {
    if (op.transpose_a)
      panel_product<true>(out, ldo, op, M, p, b, accumulate);
    else
      panel_product<false>(out, ldo, op, M, p, b, accumulate);
  }
}

}  // namespace

int PackedWeight::panel_width() { return kPanel; }

PackedWeight::PackedWeight(const float* W, int I, int O) : I_(I), O_(O) {
  if (I <= 0 || O <= 0) throw std::invalid_argument("PackedWeight: empty matrix");
  if (O % kPanel) return;  // not packable: empty()
  panels_.resize(std::size_t(I) * O);
  for (int p = 0; p < O / kPanel; ++p)
    for (int k = 0; k < I; ++k)
      std::memcpy(panels_.data() + (std::size_t(p) * I + k) * kPanel,
                  W + std::size_t(k) * O + std::size_t(p) * kPanel, sizeof(float) * kPanel);
}

void gemm_packed(float* out, const float* in, const PackedWeight& W, const float* b, int N,
                 bool accumulate) {
  if (W.empty()) throw std::invalid_argument("gemm_packed: weight not packed");
  const Operands op{in,      W.rows(), false, W.panels(), kPanel, std::int64_t(W.rows()) * kPanel,
                    W.rows()};
  run(out, W.cols(), op, N, W.cols(), b, accumulate);
}

bool gemm_takes(int n) { return n > 0 && n % kPanel == 0; }

void gemm(float* out, const float* a, bool transpose_a, const float* B, int M, int K, int n,
          const float* b, bool accumulate) {
  if (!gemm_takes(n)) throw std::invalid_argument("gemm: width not a whole number of panels");
  const Operands op{a, transpose_a ? M : K, transpose_a, B, n, kPanel, K};
  run(out, n, op, M, n, b, accumulate);
}

}  // namespace qualm::model
