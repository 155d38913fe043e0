# qualm::model — the reference VLA: layers with hand-written forward/backward over Eigen,
# backbone + flow / L1 heads, perturbation and sampling queries, weights file, trainer.
file(GLOB QUALM_MODEL_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cpp)
qualm_library(model SOURCES ${QUALM_MODEL_SOURCES}
              DEPS Eigen3::Eigen nlohmann_json::nlohmann_json)

# The model's translation units see Eigen under a private namespace (model/eigen.hpp), so
# they can be compiled for the host's SIMD width without clashing (ODR) with the Eigen
# code of other Qualm libraries linked into the same binary. Public headers expose no
# Eigen types.
option(QUALM_MODEL_NATIVE "Compile qualm::model for the build machine's CPU (-march=native)" ON)
if(QUALM_MODEL_NATIVE)
  target_compile_options(qualm_model PRIVATE -march=native)
  # GCC 12 reports false "may be used uninitialized" inside its own avx512fintrin.h
  # when Eigen uses AVX-512 intrinsics; the warning is not about Qualm code.
  target_compile_options(qualm_model PRIVATE -Wno-maybe-uninitialized)
endif()

# Eigen's GEMM and the attention loops are threaded with OpenMP; results are bit-for-bit
# deterministic for a given seed and thread count (no reductions across threads).
find_package(OpenMP)
if(OpenMP_CXX_FOUND)
  target_link_libraries(qualm_model PUBLIC OpenMP::OpenMP_CXX)
endif()
