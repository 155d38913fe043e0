// The packed inference product (see gemm.hpp): a register-blocked kernel of kRows output
// rows × one panel (two vectors) of columns, broadcasting one activation per row and depth.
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

// out[R, kPanel] (row stride ldo) = in[R, I] (row stride I) · panel [I, kPanel] + bias.
template <int R>
void block(float* out, int ldo, const float* in, int I, const float* panel, const float* bias,
           bool accumulate) {
  Vec c0[R], c1[R];
#pragma GCC unroll 16
  for (int r = 0; r < R; ++r) c0[r] = c1[r] = Vec{};
  for (int k = 0; k < I; ++k) {
    const Vec b0 = load(panel + std::size_t(k) * kPanel);
    const Vec b1 = load(panel + std::size_t(k) * kPanel + kLanes);
#pragma GCC unroll 16
    for (int r = 0; r < R; ++r) {
      const float x = in[std::size_t(r) * I + k];
      c0[r] += x * b0;
      c1[r] += x * b1;
    }
  }
  const Vec bias0 = bias ? load(bias) : Vec{}, bias1 = bias ? load(bias + kLanes) : Vec{};
#pragma GCC unroll 16
  for (int r = 0; r < R; ++r) {
    float* o = out + std::size_t(r) * ldo;
    Vec v0 = c0[r] + bias0, v1 = c1[r] + bias1;
    if (accumulate) v0 += load(o), v1 += load(o + kLanes);
    store(o, v0);
    store(o + kLanes, v1);
  }
}

template <int R>
void tail_block(int rows, float* out, int ldo, const float* in, int I, const float* panel,
                const float* bias, bool accumulate) {
  if constexpr (R > 0) {
    if (rows == R) return block<R>(out, ldo, in, I, panel, bias, accumulate);
    tail_block<R - 1>(rows, out, ldo, in, I, panel, bias, accumulate);
  }
}

// All rows of `in` against panel p.
void panel_product(float* out, const float* in, const PackedWeight& W, const float* b, int N, int p,
                   bool accumulate) {
  const int I = W.rows(), O = W.cols();
  const float* panel = W.panels() + std::size_t(p) * I * kPanel;
  const float* bias = b ? b + std::size_t(p) * kPanel : nullptr;
  float* o = out + std::size_t(p) * kPanel;
  int n = 0;
  for (; n + kRows <= N; n += kRows)
    block<kRows>(o + std::size_t(n) * O, O, in + std::size_t(n) * I, I, panel, bias, accumulate);
  if (n < N)
    tail_block<kRows - 1>(N - n, o + std::size_t(n) * O, O, in + std::size_t(n) * I, I, panel, bias,
                          accumulate);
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
  const int panels = W.cols() / kPanel;
  int nt = 1;
#ifdef _OPENMP
  // Threads only where they gain: outside a parallel region (a query's halves already use
  // both cores) and for products of a few hundred thousand multiply-adds or more.
  if (!omp_in_parallel() && std::int64_t(N) * W.rows() * W.cols() >= (1 << 19)) nt = threads();
#endif
  if (nt > panels) nt = panels;
#pragma omp parallel for schedule(static) num_threads(nt) if (nt > 1)
  for (int p = 0; p < panels; ++p) panel_product(out, in, W, b, N, p, accumulate);
}

}  // namespace qualm::model
