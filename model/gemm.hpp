// The model's float matrix products: out[N,O] = in[N,I] · W[I,O] + b, against weights
// packed once (inference, gemm_packed) or read in place (training, gemm).
//
// Why not Eigen's GEMM: a query's products are small (N = 88 rows in the action head, 306
// in the backbone; I, O ≤ 512), and Eigen repacks both operands and zeroes the output on
// every call; profiled on a query, packing and zeroing took 15 % of its time (docs/model.md,
// "Where a query's time goes"). The weights never change during inference, so they are
// packed here once per InferenceState into column panels of two vectors,
// [O / panel][I][panel], and each product reads the activations in place (row-major, one
// broadcast per row and depth) and writes each output element once, with the bias (or into
// an existing sum) added at the store. The kernel itself keeps 12 rows × 2 vectors of
// accumulators in registers (6 rows where there are 16 registers): on the AVX-512 EPYC it
// runs a 512³ product at about 220 GFLOP/s per core, as OpenBLAS's sgemm does
// (bench_torch_peer prints both), where Eigen's reached 165 in the same build.
//
// Plain C++ with GCC vector extensions (model/simd.hpp), so it compiles to whatever
// instruction set qualm::model is built for (QUALM_MODEL_ARCH): 16 floats per vector with
// AVX-512, 8 with AVX, 4 otherwise. Each output element is a sum over the depth in order,
// computed by one thread, so results do not depend on the thread count.
#pragma once

#include "model/aligned.hpp"

#include <cstddef>

namespace qualm::model {

/// W [I, O] (row-major) in column panels for gemm_packed. Empty when O is not a multiple
/// of panel_width() (those few products — the 7-wide action output — stay with Eigen).
class PackedWeight {
 public:
  PackedWeight() = default;
  PackedWeight(const float* W, int I, int O);
  bool empty() const { return panels_.empty(); }
  int rows() const { return I_; }
  int cols() const { return O_; }
  const float* panels() const { return panels_.data(); }
  /// Floats per panel: two vectors of the build's SIMD width.
  static int panel_width();

 private:
  AlignedVector<float> panels_;
  int I_ = 0, O_ = 0;
};

/// out[N, O] = in[N, I] · W + b (b may be null). With `accumulate`, out += in · W + b
/// instead (a residual branch added where it is stored). `in` and `out` must not overlap.
/// Runs on threads() threads when called outside a parallel region and the product is
/// large enough to gain; the result is the same either way.
void gemm_packed(float* out, const float* in, const PackedWeight& W, const float* b, int N,
                 bool accumulate = false);

/// The same kernel on unpacked operands, for training (weights change every step, and
/// packing a product's operands costs as much as Eigen's own): out[M, n] = op(a) · B + b,
/// or += with `accumulate`. a is [M, K] row-major, or with `transpose_a` stored as [K, M]
/// (a weight gradient in^T · dy); B [K, n] row-major; b [n] or null. Needs gemm_takes(n).
void gemm(float* out, const float* a, bool transpose_a, const float* B, int M, int K, int n,
          const float* b, bool accumulate);
/// Whether gemm and PackedWeight take a width of n columns (a multiple of panel_width()).
bool gemm_takes(int n);

}  // namespace qualm::model
