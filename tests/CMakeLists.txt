# One GoogleTest binary per component; a component's tests are built only when its
# library exists in this tree.
qualm_test(uq_test SOURCES uq_test.cpp DEPS qualm::uq)
qualm_test(base_test SOURCES base_test.cpp DEPS qualm::base)
qualm_test(uncertainty_test SOURCES uncertainty_test.cpp DEPS qualm::uncertainty_service)
qualm_test(storage_test SOURCES storage_test.cpp DEPS qualm::storage)
qualm_test(dds_test SOURCES dds_test.cpp DEPS qualm::dds qualm::uncertainty_service qualm::uq)
# DDS Security with scripts/make-certs' certificates (domains 122, 123).
qualm_test(security_test SOURCES security_test.cpp DEPS qualm::dds)
qualm_test(discovery_test SOURCES discovery_test.cpp DEPS qualm::dds qualm::uncertainty_service)
# Every topic's validator, and the readers that use it (domains 110-112; 113 in dashboard_test).
qualm_test(validation_test SOURCES validation_test.cpp
           DEPS qualm::dds qualm::uncertainty_service qualm::storage_service qualm::storage
                qualm::policy_service)

# The dataset file format (qualm::demos), without the simulator.
qualm_test(demos_test SOURCES demos_test.cpp DEPS qualm::demos)
if(TARGET qualm::sim AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/sim_test.cpp)
  qualm_test(sim_test SOURCES sim_test.cpp DEPS qualm::sim)
endif()
if(TARGET qualm::sim AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/render_test.cpp)
  qualm_test(render_test SOURCES render_test.cpp DEPS qualm::sim)
endif()
if(TARGET qualm::model AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/model_test.cpp)
  qualm_test(model_test SOURCES model_test.cpp DEPS qualm::model)
  # The hand-written float kernels (packed products, attention) against double references.
  qualm_test(kernels_test SOURCES kernels_test.cpp DEPS qualm::model)
endif()
if(TARGET qualm::dashboard AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/dashboard_test.cpp)
  qualm_test(dashboard_test SOURCES dashboard_test.cpp DEPS qualm::dashboard)
endif()
if(TARGET qualm::eval)
  qualm_test(eval_test SOURCES eval_test.cpp DEPS qualm::eval qualm::uncertainty_service)
endif()
if(TARGET qualm::robot_service AND TARGET qualm::policy_service)
  qualm_test(fleet_test SOURCES fleet_test.cpp
             DEPS qualm::robot_service qualm::policy_service qualm::storage_service
                  qualm::uncertainty_service qualm::storage)
  # Kills and restarts a real qualm-storage child process mid-run.
  qualm_test(storage_restart_test SOURCES storage_restart_test.cpp
             DEPS qualm::robot_service qualm::policy_service qualm::uncertainty_service
                  qualm::storage)
  target_compile_definitions(storage_restart_test PRIVATE
    QUALM_STORAGE_BINARY="$<TARGET_FILE:qualm-storage>")
  add_dependencies(storage_restart_test qualm-storage)
  # Start-up readiness (ServiceStatus) of a robot; domains 91 and 93.
  qualm_test(robot_test SOURCES robot_test.cpp
             DEPS qualm::robot_service qualm::policy_service qualm::uncertainty_service)
endif()
if(TARGET qualm AND TARGET qualm::dashboard)
  # The qualm command's conventions end to end on a fixture database (no DDS).
  qualm_test(cli_test SOURCES cli_test.cpp DEPS qualm::dashboard)
  target_compile_definitions(cli_test PRIVATE QUALM_BINARY="$<TARGET_FILE:qualm>")
  add_dependencies(cli_test qualm)
endif()
if(TARGET qualm)
  # `qualm eval run --shard` and `qualm eval merge` end to end: 3 shards merged into the
  # whole run's directory, byte for byte, and the refusals.
  qualm_test(eval_shard_test SOURCES eval_shard_test.cpp DEPS nlohmann_json::nlohmann_json)
  target_compile_definitions(eval_shard_test PRIVATE QUALM_BINARY="$<TARGET_FILE:qualm>")
  add_dependencies(eval_shard_test qualm)
endif()
if(TARGET qualm AND TARGET qualm-robot AND TARGET qualm-storage)
  # `qualm demo` with its real children: storage, then policy and uncertainty killed mid-run,
  # and shared services; domains 92, 94, 95.
  qualm_test(demo_test SOURCES demo_test.cpp DEPS qualm::storage)
  target_include_directories(demo_test PRIVATE ${PROJECT_SOURCE_DIR})
  target_compile_definitions(demo_test PRIVATE QUALM_BINARY="$<TARGET_FILE:qualm>")
  add_dependencies(demo_test qualm qualm-storage qualm-policy qualm-uncertainty qualm-robot)
endif()
if(TARGET qualm::replay AND TARGET qualm::robot_service AND TARGET qualm::policy_service)
  qualm_test(replay_test SOURCES replay_test.cpp
             DEPS qualm::replay qualm::robot_service qualm::policy_service qualm::storage_service
                  qualm::uncertainty_service qualm::storage)
  # `qualm replay --gate` end to end (exit 0 / 2 / 3) on the recorded test database.
  target_compile_definitions(replay_test PRIVATE QUALM_BINARY="$<TARGET_FILE:qualm>")
  add_dependencies(replay_test qualm)
  # Release gates and alert comparability; the JUnit XML read back with Fast DDS's tinyxml2.
  find_package(tinyxml2 REQUIRED)
  qualm_test(replay_gate_test SOURCES replay_gate_test.cpp DEPS qualm::replay tinyxml2::tinyxml2)
endif()

# Three hosts as three network namespaces joined by veth links (robot 1, robot 2, a base
# station), discovery through a Fast DDS discovery server, no multicast; robot 2's link cut
# for 5 s. Domain 96. Root only: it exits 77 (skipped) saying why when it cannot.
if(TARGET qualm-robot AND TARGET qualm-policy AND TARGET qualm-uncertainty
   AND TARGET qualm-storage AND TARGET qualm-dashboard)
  add_test(NAME multihost.three_hosts
           COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/multihost/multihost_test.sh
                   ${PROJECT_SOURCE_DIR} $<TARGET_FILE:qualm-robot> $<TARGET_FILE:qualm-policy>
                   $<TARGET_FILE:qualm-uncertainty> $<TARGET_FILE:qualm-storage>
                   $<TARGET_FILE:qualm-dashboard> 96)
  set_tests_properties(multihost.three_hosts PROPERTIES
                       LABELS multihost TIMEOUT 300 RUN_SERIAL TRUE SKIP_RETURN_CODE 77)
endif()

# The installed programs. Every DDS test has its own domain: 77 staged install, 78 the
# package, 79 the deploy/ units, 80 the camera bridge.
set(QUALM_INSTALLED_TARGETS qualm qualm-policy qualm-uncertainty qualm-robot qualm-storage
                            qualm-dashboard qualm-camera-bridge)
if(TARGET qualm-robot AND TARGET qualm-camera-bridge)
  # `cmake --install` into a temporary prefix, moved, run with the source tree hidden.
  add_test(NAME install.staged_prefix
           COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/install/staged_install_test.sh
                   ${CMAKE_COMMAND} ${PROJECT_SOURCE_DIR} ${PROJECT_BINARY_DIR}
                   ${PROJECT_VERSION} 77)
  # cpack's .deb, unpacked with dpkg -x and run from there (skips without web/node_modules).
  add_test(NAME install.debian_package
           COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/install/package_test.sh
                   ${CMAKE_CPACK_COMMAND} ${PROJECT_SOURCE_DIR} ${PROJECT_BINARY_DIR}
                   ${PROJECT_VERSION} 78)
  set_tests_properties(install.staged_prefix install.debian_package PROPERTIES
                       TIMEOUT 120 SKIP_RETURN_CODE 77)

  # deploy/'s unit files run as written (paths rewritten to a staged install) on a
  # shifted suite: a FailureAlert must arrive.
  qualm_test(deploy_units_test SOURCES deploy_units_test.cpp DEPS qualm::dds)
  target_include_directories(deploy_units_test PRIVATE ${PROJECT_SOURCE_DIR})
  target_compile_definitions(deploy_units_test PRIVATE
    QUALM_SOURCE_TREE="${PROJECT_SOURCE_DIR}" QUALM_BUILD_TREE="${PROJECT_BINARY_DIR}"
    QUALM_CMAKE="${CMAKE_COMMAND}")
  # It installs the build tree: the binaries must be current.
  add_dependencies(deploy_units_test ${QUALM_INSTALLED_TARGETS})

  find_package(OpenCV REQUIRED COMPONENTS core imgproc videoio)
  qualm_test(camera_bridge_test SOURCES camera_bridge_test.cpp DEPS ${OpenCV_LIBS})
  target_include_directories(camera_bridge_test PRIVATE ${PROJECT_SOURCE_DIR}
                                                        ${OpenCV_INCLUDE_DIRS})
  target_compile_definitions(camera_bridge_test PRIVATE
    QUALM_SOURCE_TREE="${PROJECT_SOURCE_DIR}"
    QUALM_POLICY_BINARY="$<TARGET_FILE:qualm-policy>"
    QUALM_UNCERTAINTY_BINARY="$<TARGET_FILE:qualm-uncertainty>"
    QUALM_CAMERA_BRIDGE_BINARY="$<TARGET_FILE:qualm-camera-bridge>")
  add_dependencies(camera_bridge_test qualm-policy qualm-uncertainty qualm-camera-bridge)
endif()

# What the fuzz targets found (fuzz/, docs/fuzzing.md), each a test of its fix.
if(TARGET qualm::dashboard AND TARGET qualm::model AND TARGET qualm::sim)
  qualm_test(fuzz_regression_test SOURCES fuzz_regression_test.cpp
             DEPS qualm::dashboard qualm::model qualm::sim qualm::dds
                  CLI11::CLI11)
endif()
