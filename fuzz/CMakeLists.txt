# libFuzzer targets (docs/fuzzing.md), one per input kind, built only with QUALM_FUZZ=ON
# and clang (scripts/fuzz makes build-fuzz/). Every target is linked with libFuzzer's main
# and AddressSanitizer + UndefinedBehaviorSanitizer; the Qualm libraries it links are
# compiled with the same sanitizers and libFuzzer's coverage (fuzzer-no-link), so a bug
# in the code under test is reported where it happens and guides the fuzzer.
if(NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
  message(FATAL_ERROR "QUALM_FUZZ needs clang (CXX=clang++): libFuzzer comes with it")
endif()

# Any UB report stops the run (as a crash the fuzzer saves), instead of printing and going on.
set(QUALM_FUZZ_SANITIZE -fsanitize=address,undefined -fno-sanitize-recover=undefined
                        -fno-omit-frame-pointer -g)
foreach(lib install topics dds uq sim storage uncertainty_service dashboard)
  target_compile_options(qualm_${lib} PRIVATE ${QUALM_FUZZ_SANITIZE} -fsanitize=fuzzer-no-link)
endforeach()
# Of qualm::model only the loader (weights file, config, vocabulary) is under test; the
# network's Eigen code, the slowest part of the build with sanitizers, is compiled as usual.
set_source_files_properties(${PROJECT_SOURCE_DIR}/model/weights.cpp
                            ${PROJECT_SOURCE_DIR}/model/config.cpp
                            DIRECTORY ${PROJECT_SOURCE_DIR}/model
                            PROPERTIES COMPILE_OPTIONS "${QUALM_FUZZ_SANITIZE};-fsanitize=fuzzer-no-link")

# The generated TypeObject code (fastddsgen -typeobject) includes Fast DDS headers whose
# comparison operators clang 14 finds ambiguous in C++20 (reversed candidates); it is not
# ours and compiles as C++17.
set_target_properties(qualm_topics PROPERTIES CXX_STANDARD 17)

add_custom_target(fuzz)  # builds every target below
function(qualm_fuzz_target name)
  cmake_parse_arguments(ARG "" "" "DEPS" ${ARGN})
  add_executable(${name} ${name}.cpp)
  target_compile_options(${name} PRIVATE ${QUALM_WARNINGS} ${QUALM_FUZZ_SANITIZE} -fsanitize=fuzzer)
  target_link_options(${name} PRIVATE ${QUALM_FUZZ_SANITIZE} -fsanitize=fuzzer)
  target_include_directories(${name} PRIVATE ${PROJECT_SOURCE_DIR})
  target_compile_definitions(${name} PRIVATE QUALM_FUZZ_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
  target_link_libraries(${name} PRIVATE ${ARG_DEPS})
  add_dependencies(fuzz ${name})
endfunction()

qualm_fuzz_target(fuzz_weights DEPS qualm::model)
qualm_fuzz_target(fuzz_scenes DEPS qualm::sim)
qualm_fuzz_target(fuzz_calibration DEPS qualm::uq)
qualm_fuzz_target(fuzz_robot_config DEPS qualm::dds)
qualm_fuzz_target(fuzz_topics DEPS qualm::uncertainty_service qualm::storage qualm::dashboard)
qualm_fuzz_target(fuzz_dashboard_api DEPS qualm::dashboard)
qualm_fuzz_target(fuzz_http_front DEPS qualm::dashboard)
qualm_fuzz_target(fuzz_episode_filter DEPS qualm::dashboard qualm::storage CLI11::CLI11)

# The binary seeds of fuzz/corpus/ (serialized topic samples, a tiny weights file) are made
# by this program from the tests' sample builders; it is run by hand when a format changes.
add_executable(fuzz_make_seeds make_seeds.cpp)
target_compile_options(fuzz_make_seeds PRIVATE ${QUALM_WARNINGS} ${QUALM_FUZZ_SANITIZE})
target_link_options(fuzz_make_seeds PRIVATE ${QUALM_FUZZ_SANITIZE})
target_include_directories(fuzz_make_seeds PRIVATE ${PROJECT_SOURCE_DIR})
target_link_libraries(fuzz_make_seeds PRIVATE qualm::model qualm::dds)
