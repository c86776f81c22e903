# ctest installed_consumer: install BUILD_DIR into a scratch prefix, then configure, build and run
# the consumer project against it. Arguments: BUILD_DIR SOURCE_DIR WORK_DIR GENERATOR.
file(REMOVE_RECURSE "${WORK_DIR}")
function(step what)
  execute_process(COMMAND ${ARGN} RESULT_VARIABLE rc OUTPUT_VARIABLE out ERROR_VARIABLE err)
  if(NOT rc EQUAL 0)
    message(FATAL_ERROR "${what} failed (${rc}):\n${out}\n${err}")
  endif()
  message(STATUS "${what}: ok\n${out}")
endfunction()
step(install "${CMAKE_COMMAND}" --install "${BUILD_DIR}" --prefix "${WORK_DIR}/prefix")
step(configure "${CMAKE_COMMAND}" -S "${SOURCE_DIR}/cpp/tests/consumer" -B "${WORK_DIR}/build" -G "${GENERATOR}"
     "-DCMAKE_PREFIX_PATH=${WORK_DIR}/prefix" -DCMAKE_BUILD_TYPE=Release)
step(build "${CMAKE_COMMAND}" --build "${WORK_DIR}/build")
step(run "${WORK_DIR}/build/consumer")
