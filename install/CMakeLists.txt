# qualm::install: where a Qualm program finds its shipped files (QoS profiles, web pages,
# scenes, models) from a source tree or an installed prefix (paths.hpp), and the version
# every binary prints (version.hpp, generated from project()). The install() and CPack
# rules that lay out the prefix are in cmake/QualmPackage.cmake.
include(GNUInstallDirs)
configure_file(version.hpp.in ${CMAKE_CURRENT_BINARY_DIR}/generated/install/version.hpp @ONLY)
# How to get from an installed executable to its data directory ("../share/qualm"), so
# the C++ side follows the layout the install rules make.
file(RELATIVE_PATH QUALM_DATA_FROM_BIN /prefix/${CMAKE_INSTALL_BINDIR}
     /prefix/${CMAKE_INSTALL_DATADIR}/qualm)
qualm_library(install SOURCES paths.cpp)
target_include_directories(qualm_install PUBLIC ${CMAKE_CURRENT_BINARY_DIR}/generated)
target_compile_definitions(qualm_install PRIVATE QUALM_SOURCE_TREE="${PROJECT_SOURCE_DIR}"
                                                 QUALM_DATA_FROM_BIN="${QUALM_DATA_FROM_BIN}")
