# Layering, enforced by the build. Sources include headers as "folder/header.h", but no target has
# the repository root as an include directory: a folder's headers are reached through links in
# build/include/<folder>, so a target sees only the folders that it, or a library it links, names here.
#
# revisit_headers(<target> <folder> [INTERNAL <header>...])
#   On a library: its own sources see all of <folder> (build/include/<folder>/all/<folder>, one link
#   to the folder). Whatever links it sees <folder>/*.h except the INTERNAL headers and any
#   *_internal.h (build/include/<folder>/public/<folder>/, one link per header). An INTERFACE
#   library publishes its headers only.
#   On an executable: it sees all of <folder>, privately. That is for its own folder's headers
#   (bench/, client/cli/), or, as a visible exception with its reason beside it, for a test that
#   needs a library's internal headers.
function(revisit_headers target folder)
  cmake_parse_arguments(PARSE_ARGV 2 arg "" "" "INTERNAL")
  set(source "${PROJECT_SOURCE_DIR}/${folder}")
  set(root "${PROJECT_BINARY_DIR}/include/${folder}")
  if(NOT IS_DIRECTORY "${source}")
    message(FATAL_ERROR "revisit_headers(${target} ${folder}): no folder ${source}")
  endif()
  get_target_property(type ${target} TYPE)
  if(NOT type STREQUAL "INTERFACE_LIBRARY")
    file(MAKE_DIRECTORY "${root}/all")
    file(CREATE_LINK "${source}" "${root}/all/${folder}" SYMBOLIC)
    target_include_directories(${target} PRIVATE "${root}/all")
  endif()
  if(type MATCHES "LIBRARY$")
    foreach(header IN LISTS arg_INTERNAL)
      if(NOT EXISTS "${source}/${header}")
        message(FATAL_ERROR "revisit_headers(${target} ${folder}): no internal header ${folder}/${header}")
      endif()
    endforeach()
    # Made again at each configure, so that a removed or newly internal header is not left behind;
    # CONFIGURE_DEPENDS reconfigures when a header is added or removed.
    file(GLOB headers CONFIGURE_DEPENDS RELATIVE "${source}" "${source}/*.h")
    file(REMOVE_RECURSE "${root}/public")
    file(MAKE_DIRECTORY "${root}/public/${folder}")
    foreach(header IN LISTS headers)
      if(NOT header IN_LIST arg_INTERNAL AND NOT header MATCHES "_internal\\.h$")
        file(CREATE_LINK "${source}/${header}" "${root}/public/${folder}/${header}" SYMBOLIC)
      endif()
    endforeach()
    target_include_directories(${target} INTERFACE "$<BUILD_INTERFACE:${root}/public>")
  endif()
endfunction()
