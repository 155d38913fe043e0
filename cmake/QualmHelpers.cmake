# qualm_library(<name> SOURCES ... [DEPS ...] [PRIVATE_DEPS ...])
# One library per component folder, exported as qualm::<name>, headers included as
# "<folder>/<header>.hpp" from the repository root.
function(qualm_library name)
  cmake_parse_arguments(ARG "" "" "SOURCES;DEPS;PRIVATE_DEPS" ${ARGN})
  add_library(qualm_${name} STATIC ${ARG_SOURCES})
  add_library(qualm::${name} ALIAS qualm_${name})
  target_include_directories(qualm_${name} PUBLIC ${PROJECT_SOURCE_DIR})
  target_compile_options(qualm_${name} PRIVATE ${QUALM_WARNINGS})
  target_link_libraries(qualm_${name} PUBLIC ${ARG_DEPS} PRIVATE ${ARG_PRIVATE_DEPS})
endfunction()

# qualm_test(<name> SOURCES ... DEPS ...): one GoogleTest binary, its tests registered
# with ctest one by one so a failure names the test.
function(qualm_test name)
  cmake_parse_arguments(ARG "" "" "SOURCES;DEPS" ${ARGN})
  add_executable(${name} ${ARG_SOURCES})
  target_compile_options(${name} PRIVATE ${QUALM_WARNINGS})
  target_link_libraries(${name} PRIVATE ${ARG_DEPS} GTest::gtest GTest::gtest_main)
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60
                       WORKING_DIRECTORY ${PROJECT_SOURCE_DIR}
                       PROPERTIES ENVIRONMENT "QUALM_SOURCE_DIR=${PROJECT_SOURCE_DIR}")
endfunction()
