# qualm::model — the reference VLA: layers with hand-written forward/backward over Eigen,
# backbone + flow / L1 heads, perturbation and sampling queries, weights file, trainer.
# qualm::demos is public: the trainer's header takes its demonstrations (demos::Demo).
file(GLOB QUALM_MODEL_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cpp)
qualm_library(model SOURCES ${QUALM_MODEL_SOURCES}
              DEPS Eigen3::Eigen nlohmann_json::nlohmann_json qualm::demos
              PRIVATE_DEPS qualm::base)

# The model's translation units see Eigen under a private namespace (model/eigen.hpp), so
# they can be compiled for the host's SIMD width without clashing (ODR) with the Eigen
# code of other Qualm libraries linked into the same binary. Public headers expose no
# Eigen types.
# QUALM_MODEL_ARCH is the -march it gets: "native" (the default: fastest on the build
# machine, and its float results follow that CPU's instruction set), an x86-64 level
# ("x86-64-v2", "x86-64-v3" = AVX2 + FMA, "x86-64-v4" = AVX-512) for a binary that runs
# on every CPU of that level (scripts/test-isa builds one per level), or "" for the
# compiler's default. The build records it (model::build_isa) with every result.
set(QUALM_MODEL_ARCH "native" CACHE STRING
    "-march for qualm::model: native, x86-64-v2, x86-64-v3, x86-64-v4, or empty")
if(QUALM_MODEL_ARCH)
  target_compile_options(qualm_model PRIVATE -march=${QUALM_MODEL_ARCH})
  # GCC 12 reports false "may be used uninitialized" inside its own avx512fintrin.h
  # when Eigen uses AVX-512 intrinsics; the warning is not about Qualm code.
  target_compile_options(qualm_model PRIVATE -Wno-maybe-uninitialized)
endif()
target_compile_definitions(qualm_model PRIVATE QUALM_MODEL_ARCH="${QUALM_MODEL_ARCH}")

# Eigen's GEMM and the attention loops are threaded with OpenMP; results are bit-for-bit
# deterministic for a given seed and thread count (no reductions across threads).
find_package(OpenMP)
if(OpenMP_CXX_FOUND)
  target_link_libraries(qualm_model PUBLIC OpenMP::OpenMP_CXX)
endif()
