#include "model/build_info.hpp"

#include <fstream>

#ifndef QUALM_MODEL_ARCH
#define QUALM_MODEL_ARCH ""
#endif

namespace qualm::model {

std::string build_simd() {
  // Compiled into qualm::model, so these macros are the model's own -march.
#if defined(__AVX512F__)
  return "avx512f+fma";
#elif defined(__AVX2__) && defined(__FMA__)
  return "avx2+fma";
#elif defined(__AVX2__)
  return "avx2";
#elif defined(__AVX__)
  return "avx";
#elif defined(__SSE4_2__)
  return "sse4.2";
#else
  return "sse2";
#endif
}

std::string build_isa() {
  const std::string arch = QUALM_MODEL_ARCH;
  return (arch.empty() ? std::string("default") : arch) + " " + build_simd();
}

std::string cpu_model() {
  std::ifstream in("/proc/cpuinfo");
  for (std::string line; std::getline(in, line);) {
    if (line.rfind("model name", 0) != 0) continue;
    const auto colon = line.find(':');
    if (colon == std::string::npos) break;
    auto name = line.substr(colon + 1);
    name.erase(0, name.find_first_not_of(" \t"));
    return name.empty() ? "unknown" : name;
  }
  return "unknown";
}

}  // namespace qualm::model
