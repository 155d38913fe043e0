// One parallel-for: `body(i)` for i in [0, n) on up to `threads` OpenMP threads, handing
// out one index at a time (episodes and demos differ a lot in length). The first exception
// a body throws stops the hand-out and is rethrown on the calling thread once the running
// bodies have returned. Nested inside another OpenMP region it runs on the caller's thread.
//
//   base::parallel_for(specs.size(), threads, [&](std::size_t i) { run(specs[i]); });
//
// Thread-safety: `body` runs concurrently with itself; it guards what it shares.
#pragma once

#include <atomic>
#include <cstddef>
#include <exception>
#include <mutex>

namespace qualm::base {

template <typename Body>
void parallel_for(std::size_t n, int threads, Body&& body) {
  std::exception_ptr error;
  std::mutex error_mutex;
  std::atomic<bool> failed{false};
  const long count = long(n);
#pragma omp parallel for schedule(dynamic, 1) num_threads(threads < 1 ? 1 : threads)
  for (long i = 0; i < count; ++i) {
    if (failed.load(std::memory_order_relaxed)) continue;
    try {
      body(std::size_t(i));
    } catch (...) {
      std::lock_guard lock(error_mutex);
      if (!error) error = std::current_exception();
      failed = true;
    }
  }
  if (error) std::rethrow_exception(error);
}

}  // namespace qualm::base
