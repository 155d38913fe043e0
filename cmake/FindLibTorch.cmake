# FindLibTorch: LibTorch's C++ API, as the imported target LibTorch::LibTorch.
#
# LibTorch's own TorchConfig.cmake is used when there is one (Debian's libtorch-dev 1.13
# ships it in /usr/lib/<triplet>/cmake/Torch, as does the upstream zip); otherwise the
# header and the three libraries are looked for directly. Sets LibTorch_FOUND; quiet and
# harmless when LibTorch is absent.
find_package(Torch CONFIG QUIET)
if(Torch_FOUND)
  if(NOT TARGET LibTorch::LibTorch)
    add_library(LibTorch::LibTorch INTERFACE IMPORTED)
    target_link_libraries(LibTorch::LibTorch INTERFACE ${TORCH_LIBRARIES})
    target_include_directories(LibTorch::LibTorch SYSTEM INTERFACE ${TORCH_INCLUDE_DIRS})
  endif()
  set(LibTorch_FOUND TRUE)
  return()
endif()

find_path(LibTorch_API_INCLUDE_DIR torch/torch.h PATH_SUFFIXES torch/csrc/api/include)
find_path(LibTorch_INCLUDE_DIR torch/script.h)
find_library(LibTorch_TORCH_LIBRARY torch)
find_library(LibTorch_TORCH_CPU_LIBRARY torch_cpu)
find_library(LibTorch_C10_LIBRARY c10)

include(FindPackageHandleStandardArgs)
find_package_handle_standard_args(
  LibTorch REQUIRED_VARS LibTorch_API_INCLUDE_DIR LibTorch_INCLUDE_DIR LibTorch_TORCH_LIBRARY
                         LibTorch_TORCH_CPU_LIBRARY LibTorch_C10_LIBRARY)

if(LibTorch_FOUND AND NOT TARGET LibTorch::LibTorch)
  add_library(LibTorch::LibTorch INTERFACE IMPORTED)
  # SYSTEM: torch's headers are not held to Qualm's -Wall -Wextra.
  target_include_directories(LibTorch::LibTorch SYSTEM INTERFACE ${LibTorch_INCLUDE_DIR}
                                                                  ${LibTorch_API_INCLUDE_DIR})
  target_link_libraries(LibTorch::LibTorch INTERFACE ${LibTorch_TORCH_LIBRARY}
                                                     ${LibTorch_TORCH_CPU_LIBRARY}
                                                     ${LibTorch_C10_LIBRARY})
endif()
mark_as_advanced(LibTorch_API_INCLUDE_DIR LibTorch_INCLUDE_DIR LibTorch_TORCH_LIBRARY
                 LibTorch_TORCH_CPU_LIBRARY LibTorch_C10_LIBRARY)
