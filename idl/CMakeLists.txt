# Generates the C++ types of idl/qualm.idl with fastddsgen into the build folder
# (never committed) and compiles them as qualm::topics.
find_program(FASTDDSGEN fastddsgen REQUIRED)
set(QUALM_IDL ${CMAKE_CURRENT_SOURCE_DIR}/qualm.idl)
set(QUALM_GEN_DIR ${CMAKE_CURRENT_BINARY_DIR}/generated/idl)
set(QUALM_GEN_SOURCES
    ${QUALM_GEN_DIR}/qualm.h ${QUALM_GEN_DIR}/qualm.cxx
    ${QUALM_GEN_DIR}/qualmPubSubTypes.h ${QUALM_GEN_DIR}/qualmPubSubTypes.cxx)
add_custom_command(
  OUTPUT ${QUALM_GEN_SOURCES}
  COMMAND ${CMAKE_COMMAND} -E make_directory ${QUALM_GEN_DIR}
  COMMAND ${FASTDDSGEN} -replace -d ${QUALM_GEN_DIR} ${QUALM_IDL} > /dev/null
  DEPENDS ${QUALM_IDL}
  COMMENT "fastddsgen: generating DDS types from idl/qualm.idl"
  VERBATIM)

add_library(qualm_topics STATIC ${QUALM_GEN_SOURCES})
add_library(qualm::topics ALIAS qualm_topics)
# Generated code: included as "idl/qualm.h"; compiled without Qualm's warning flags.
target_include_directories(qualm_topics PUBLIC ${CMAKE_CURRENT_BINARY_DIR}/generated)
target_link_libraries(qualm_topics PUBLIC fastrtps fastcdr)
set_target_properties(qualm_topics PROPERTIES POSITION_INDEPENDENT_CODE ON)
