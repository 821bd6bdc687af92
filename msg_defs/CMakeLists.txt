cmake_minimum_required(VERSION 3.21)  # 3.21: DIRECTORY property IMPORTED_TARGETS
project(diffdesign_msgs C CXX)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)

# --- Quirk (a) of the PyPI ROS 2 wheels (harmless on a full ROS install) ---------------------
# The exported `<pkg>::<pkg>__rosidl_generator_py` targets of the wheels list the Python include
# and NumPy include folders of the wheels' build host (/opt/python/cp311-cp311/include/python3.11
# and /opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include) in their
# INTERFACE_INCLUDE_DIRECTORIES. CMake refuses to generate when an imported target names a folder
# that does not exist. Replace each such *missing* entry by the local Python's (or NumPy's)
# include folder. Entries that exist (a full ROS install) are left untouched, so the fix is a
# no-op there. It runs deferred, at the end of this directory, so it also covers the imported
# targets that rosidl_generate_interfaces() pulls in itself (service_msgs, action_msgs, ...).
function(diffdesign_msgs_fix_python_include_dirs)
  get_property(_imported DIRECTORY "${CMAKE_CURRENT_SOURCE_DIR}" PROPERTY IMPORTED_TARGETS)
  foreach(_tgt IN LISTS _imported)
    if(NOT _tgt MATCHES "__rosidl_generator_py$")
      continue()
    endif()
    get_target_property(_dirs ${_tgt} INTERFACE_INCLUDE_DIRECTORIES)
    if(NOT _dirs)
      continue()
    endif()
    set(_new "")
    set(_changed FALSE)
    foreach(_dir IN LISTS _dirs)
      if(EXISTS "${_dir}" OR _dir MATCHES "^\\$<")
        list(APPEND _new "${_dir}")
        continue()
      endif()
      set(_changed TRUE)
      if(NOT DEFINED _py_include)
        find_package(Python3 REQUIRED COMPONENTS Interpreter Development NumPy)
        set(_py_include "${Python3_INCLUDE_DIRS}")
        set(_np_include "${Python3_NumPy_INCLUDE_DIRS}")
      endif()
      if(_dir MATCHES "/numpy/(_core/|core/)?include$")
        list(APPEND _new ${_np_include})
      elseif(_dir MATCHES "/include/python3\\.[0-9]+[a-z]*$")
        list(APPEND _new ${_py_include})
      endif()
      # any other missing entry is dropped: it cannot be used by this build anyway
      message(STATUS "diffdesign_msgs: ${_tgt}: replaced missing include dir ${_dir}")
    endforeach()
    if(_changed)
      list(REMOVE_DUPLICATES _new)
      set_target_properties(${_tgt} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_new}")
    endif()
  endforeach()
endfunction()
cmake_language(DEFER DIRECTORY "${CMAKE_CURRENT_SOURCE_DIR}"
  CALL diffdesign_msgs_fix_python_include_dirs)
# ----------------------------------------------------------------------------------------------

# --- Relative RPATH (harmless everywhere) ------------------------------------------------------
# The generated Python extension modules (lib/python3.X/site-packages/diffdesign_msgs/*.so) link
# this package's own libraries in lib/; colcon/ament install them without an RPATH, so by default
# they load only when lib/ is on LD_LIBRARY_PATH at process start. An $ORIGIN-relative RUNPATH
# lets them load from wherever the install tree is. (The rmw still dlopen()s the
# libdiffdesign_msgs__rosidl_typesupport_*.so by bare name, so a process must either start with
# install/setup.bash sourced or preload those libraries by full path: see README.md.)
if(NOT CMAKE_INSTALL_RPATH)
  set(CMAKE_INSTALL_RPATH "$ORIGIN;$ORIGIN/../../..")
endif()
# ----------------------------------------------------------------------------------------------

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TaskSpec.msg"
  "msg/DesignBatch.msg"
  "msg/EnergyBatch.msg"
  "srv/Simulate.srv"
  "srv/Evaluate.srv"
  "srv/SampleDesigns.srv"
  "srv/RetrainPrior.srv"
  "action/Optimize.action"
  DEPENDENCIES std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
