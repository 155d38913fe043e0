# One GoogleTest binary per component; a component's tests are built only when its
# library exists in this tree.
qualm_test(uq_test SOURCES uq_test.cpp DEPS qualm::uq)
qualm_test(uncertainty_test SOURCES uncertainty_test.cpp DEPS qualm::uncertainty_service qualm::calibration)
qualm_test(storage_test SOURCES storage_test.cpp DEPS qualm::storage)
qualm_test(dds_test SOURCES dds_test.cpp DEPS qualm::dds qualm::uncertainty_service qualm::uq)
qualm_test(discovery_test SOURCES discovery_test.cpp DEPS qualm::dds qualm::uncertainty_service)

if(TARGET qualm::sim AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/sim_test.cpp)
  qualm_test(sim_test SOURCES sim_test.cpp DEPS qualm::sim)
endif()
if(TARGET qualm::sim AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/render_test.cpp)
  qualm_test(render_test SOURCES render_test.cpp DEPS qualm::sim)
endif()
if(TARGET qualm::model AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/model_test.cpp)
  qualm_test(model_test SOURCES model_test.cpp DEPS qualm::model)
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
endif()
if(TARGET qualm::replay AND TARGET qualm::robot_service AND TARGET qualm::policy_service)
  qualm_test(replay_test SOURCES replay_test.cpp
             DEPS qualm::replay qualm::robot_service qualm::policy_service qualm::storage_service
                  qualm::uncertainty_service qualm::storage)
endif()
