// Private to qualm::model's .cpp files: Eigen under its own namespace.
//
// qualm::model is compiled with -march=native (AVX2/AVX-512) while other Qualm libraries
// are not. Eigen's inline functions (aligned_malloc, GEMM kernels) would otherwise be
// emitted under the same mangled names with different code and alignment assumptions, and
// the linker would keep one copy for the whole binary (an ODR violation that can crash).
// Renaming the namespace gives the model's Eigen distinct symbols. Include this before any
// other header that could include Eigen; never include it from a public header.
#pragma once

#define Eigen qualm_model_eigen
#include <Eigen/Core>

namespace qualm::model::detail {

template <class T>
using MatR = Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
template <class T>
using MapR = Eigen::Map<MatR<T>>;
template <class T>
using CMapR = Eigen::Map<const MatR<T>>;
template <class T>
using VecR = Eigen::Matrix<T, 1, Eigen::Dynamic>;  // row vector
template <class T>
using MapV = Eigen::Map<VecR<T>>;
template <class T>
using CMapV = Eigen::Map<const VecR<T>>;
// Matrix with an explicit row stride (e.g. the Q, K or V third of a fused QKV buffer).
template <class T>
using StrideMap = Eigen::Map<MatR<T>, 0, Eigen::OuterStride<>>;
template <class T>
using CStrideMap = Eigen::Map<const MatR<T>, 0, Eigen::OuterStride<>>;

}  // namespace qualm::model::detail
