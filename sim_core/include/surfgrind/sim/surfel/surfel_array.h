// SurfelArray<T>: the std::vector used for per-surfel arrays. Large arrays are backed by
// transparent huge pages (2 MiB, madvise), and resizing does not zero-fill trivially
// constructible elements, because page faults and zeroing, not arithmetic, bound a
// million-surfel build on a VM (docs/PERFORMANCE.md).
#pragma once

#include <sys/mman.h>

#include <cstdlib>
#include <memory>
#include <new>
#include <type_traits>
#include <vector>

namespace surfgrind::sim {

template <class T>
class SurfelAllocator {
 public:
  using value_type = T;
  SurfelAllocator() noexcept = default;
  template <class U>
  SurfelAllocator(const SurfelAllocator<U>&) noexcept {}

  static constexpr size_t kHuge = size_t{2} << 20;  // 2 MiB

  T* allocate(size_t n) {
    const size_t bytes = n * sizeof(T);
    if (bytes < 2 * kHuge) return std::allocator<T>().allocate(n);
    const size_t rounded = (bytes + kHuge - 1) / kHuge * kHuge;
    void* p = std::aligned_alloc(kHuge, rounded);
    if (p == nullptr) throw std::bad_alloc();
    ::madvise(p, rounded, MADV_HUGEPAGE);  // advice only: harmless where THP is off
    return static_cast<T*>(p);
  }
  void deallocate(T* p, size_t n) noexcept {
    if (n * sizeof(T) < 2 * kHuge) {
      std::allocator<T>().deallocate(p, n);
    } else {
      std::free(p);
    }
  }
  // resize() default-initialises (no zero fill) trivially constructible elements.
  template <class U>
  void construct(U* p) noexcept(std::is_nothrow_default_constructible_v<U>) {
    ::new (static_cast<void*>(p)) U;
  }
  template <class U, class... Args>
  void construct(U* p, Args&&... args) {
    ::new (static_cast<void*>(p)) U(std::forward<Args>(args)...);
  }
  template <class U>
  bool operator==(const SurfelAllocator<U>&) const noexcept {
    return true;
  }
};

template <class T>
using SurfelArray = std::vector<T, SurfelAllocator<T>>;

}  // namespace surfgrind::sim
