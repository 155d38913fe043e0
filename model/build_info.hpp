// What a result depends on besides the code and the seed: the instruction set qualm::model
// was compiled for, the CPU it runs on and the model thread count. Float results (chunks,
// scores, trained weights) are bit-identical only for the same build, instruction set and
// thread count: another -march changes which SIMD width and which fused multiply-adds
// Eigen's kernels use, so sums round differently. Every recorded result carries these
// (run.json, the models and episodes tables), so a comparison can tell exact from near.
#pragma once

#include <string>

namespace qualm::model {

/// The -march qualm::model was built with and the widest SIMD it enables, e.g.
/// "native avx512f+fma" or "x86-64-v3 avx2+fma" (the build's QUALM_MODEL_ARCH).
std::string build_isa();
/// The instruction-set part only ("avx512f+fma", "avx2+fma", "sse4.2", "sse2"): two
/// builds with the same value compute the same floats for the same input and threads.
std::string build_simd();
/// The CPU's model name from /proc/cpuinfo, or "unknown".
std::string cpu_model();

}  // namespace qualm::model
