// 64-byte aligned buffers. Eigen's vectorised reductions peel a data-dependent number of
// scalar elements before an aligned boundary, so the rounding of a sum can depend on a
// buffer's address. Every model buffer is 64-byte aligned, which makes results depend on
// the inputs only (bit-for-bit determinism across runs, states and resumed trainings).
#pragma once

#include <cstddef>
#include <new>
#include <vector>

namespace qualm::model {

template <class T>
struct AlignedAllocator {
  using value_type = T;
  static constexpr std::align_val_t kAlign{64};
  AlignedAllocator() noexcept = default;
  template <class U>
  AlignedAllocator(const AlignedAllocator<U>&) noexcept {}
  T* allocate(std::size_t n) { return static_cast<T*>(::operator new(n * sizeof(T), kAlign)); }
  void deallocate(T* p, std::size_t) noexcept { ::operator delete(p, kAlign); }
  template <class U>
  bool operator==(const AlignedAllocator<U>&) const noexcept {
    return true;
  }
};

template <class T>
using AlignedVector = std::vector<T, AlignedAllocator<T>>;

}  // namespace qualm::model
