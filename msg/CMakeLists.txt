cmake_minimum_required(VERSION 3.8)
project(ridematch_msgs)

find_package(ament_cmake REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(rosidl_default_generators REQUIRED)

# The Rust types of ridematch are generated from these same files at build time (build.rs):
# keep this list and the files in msg/ and srv/ in step (a test checks it).
rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Episode.msg"
  "msg/DemandShock.msg"
  "msg/RideRequest.msg"
  "msg/DriverState.msg"
  "msg/RideEvent.msg"
  "msg/WorldTick.msg"
  "msg/MatchDecision.msg"
  "msg/Assignment.msg"
  "msg/Assignments.msg"
  "msg/NodeCounters.msg"
  "msg/Progress.msg"
  "msg/WorldSnapshot.msg"
  "msg/RideStats.msg"
  "srv/MatchBatch.srv"
  DEPENDENCIES builtin_interfaces
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
