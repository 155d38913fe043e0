// Private to qualm::model's .cpp files: one float vector of the SIMD width the library is
// built for (QUALM_MODEL_ARCH), as a GCC vector extension, so the kernels written with it
// (gemm.cpp, the attention in layers.cpp) compile to AVX-512, AVX2 or SSE alike.
#pragma once

#include <cstring>

namespace qualm::model::simd {

#if defined(__AVX512F__)
inline constexpr int kLanes = 16;
inline constexpr int kRegisters = 32;
#elif defined(__AVX__)
inline constexpr int kLanes = 8;
inline constexpr int kRegisters = 16;
#else
inline constexpr int kLanes = 4;
inline constexpr int kRegisters = 16;
#endif

typedef float Vec __attribute__((vector_size(kLanes * sizeof(float))));

/// A float vector of L lanes (L ≤ kLanes), e.g. half a register.
template <int L>
struct VecOf {
  typedef float type __attribute__((vector_size(L * sizeof(float))));
};

template <class V = Vec>
inline V load(const float* p) {
  V v;
  std::memcpy(&v, p, sizeof v);  // one unaligned vector load
  return v;
}
template <class V = Vec>
inline void store(float* p, const V& v) {
  std::memcpy(p, &v, sizeof v);
}

}  // namespace qualm::model::simd
