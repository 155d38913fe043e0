# services/common is added from the top level (it is the qualm::dds library every
# service and tool links). Each service folder below holds one executable.
file(GLOB QUALM_SERVICE_DIRS LIST_DIRECTORIES true ${CMAKE_CURRENT_SOURCE_DIR}/*)
foreach(dir ${QUALM_SERVICE_DIRS})
  get_filename_component(name ${dir} NAME)
  if(NOT name STREQUAL "common" AND EXISTS ${dir}/CMakeLists.txt)
    add_subdirectory(${name})
  endif()
endforeach()
