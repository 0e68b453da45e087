cmake_minimum_required(VERSION 3.22)
project(pushpredict_interfaces C CXX)

if(NOT CMAKE_C_STANDARD)
  set(CMAKE_C_STANDARD 99)
endif()
if(NOT CMAKE_CXX_STANDARD)
  set(CMAKE_CXX_STANDARD 17)
endif()

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)

set(_interface_deps builtin_interfaces std_msgs geometry_msgs nav_msgs action_msgs)
foreach(_dep IN LISTS _interface_deps)
  find_package(${_dep} REQUIRED)
endforeach()

# --- Work-around for the ROS 2 pip wheels -------------------------------------------------
# The wheels' exported `<pkg>::<pkg>__rosidl_generator_py` targets carry the include
# directories of the machine they were built on (/opt/python/cp311-cp311/...), and CMake
# refuses to generate with "includes non-existent path". Replace them with this interpreter's
# Python and NumPy include directories. This must run after every dependency was found
# (find_package above loads them and, transitively, their own dependencies) and before
# rosidl_generate_interfaces links our Python extension against them.
find_package(Python3 REQUIRED COMPONENTS Interpreter Development.Module NumPy)
set(_py_includes ${Python3_INCLUDE_DIRS} ${Python3_NumPy_INCLUDE_DIRS})
get_property(_imported DIRECTORY PROPERTY IMPORTED_TARGETS)
set(_patched "")
foreach(_target IN LISTS _imported)
  if(_target MATCHES "__rosidl_generator_py$")
    get_target_property(_inc ${_target} INTERFACE_INCLUDE_DIRECTORIES)
    if(_inc)
      set(_fixed "")
      foreach(_dir IN LISTS _inc)
        if(EXISTS "${_dir}")
          list(APPEND _fixed "${_dir}")
        endif()
      endforeach()
      list(APPEND _fixed ${_py_includes})
      list(REMOVE_DUPLICATES _fixed)
      set_target_properties(${_target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_fixed}")
      list(APPEND _patched ${_target})
    endif()
  endif()
endforeach()
list(LENGTH _patched _n_patched)
message(STATUS "pushpredict_interfaces: set Python/NumPy include dirs on ${_n_patched} "
  "imported *__rosidl_generator_py targets")
# -------------------------------------------------------------------------------------------

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/PushParameters.msg"
  "msg/PushEpisode.msg"
  "msg/Prediction.msg"
  "srv/PredictPush.srv"
  "srv/PredictPushes.srv"
  "srv/ListModels.srv"
  "srv/LoadModel.srv"
  "srv/Retrain.srv"
  "action/ExecutePush.action"
  "action/PushToGoal.action"
  DEPENDENCIES ${_interface_deps}
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
