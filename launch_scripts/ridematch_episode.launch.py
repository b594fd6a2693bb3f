"""ROS 2 launch file: one ridematch episode (matcher, match_maker, recorder, demand_generator).

    ros2 launch launch_scripts/ridematch_episode.launch.py mode:=hailing policy:=ppo seed:=1

No ROS 2 distribution can be installed on this repository's machines, so `ros2 launch` itself is
not run here; tests/python/check_launch.py evaluates this description with `launch`'s semantics
(defaults, overrides, substitutions) and the tests check that every command line it yields is
accepted by the binary, and launch_scripts/episode.sh starts and tests the same four processes.
Build first: `cargo build --release`. The nodes are plain executables, so they are launched with
ExecuteProcess; they bind to loopback only unless all_interfaces:=true. namespace:=/fleet_a puts
all four nodes and their topics under /fleet_a.
"""
import os

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess, RegisterEventHandler, Shutdown
from launch.event_handlers import OnProcessExit
from launch.substitutions import LaunchConfiguration

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.join(ROOT, "target", "release", "ridematch")


def generate_launch_description():
    mode = LaunchConfiguration("mode")
    policy = LaunchConfiguration("policy")
    seed = LaunchConfiguration("seed")
    bags = LaunchConfiguration("bags_dir")
    # One token, never an empty argument: `--all-interfaces=false` is the loopback default.
    net = ["--all-interfaces=", LaunchConfiguration("all_interfaces")]
    common = ["--domain-id", LaunchConfiguration("domain_id"), net, "--namespace", LaunchConfiguration("namespace")]
    world = ExecuteProcess(
        cmd=[BIN, "node", "demand-generator", "--mode", mode, "--seed", seed, "--with-recorder", *common],
        output="screen",
    )
    return LaunchDescription([
        DeclareLaunchArgument("mode", default_value="hailing"),
        DeclareLaunchArgument("policy", default_value="ppo"),
        DeclareLaunchArgument("seed", default_value="1"),
        DeclareLaunchArgument("bags_dir", default_value=os.path.join(ROOT, "bags")),
        DeclareLaunchArgument("domain_id", default_value=os.environ.get("ROS_DOMAIN_ID", "0")),
        DeclareLaunchArgument("all_interfaces", default_value="false"),
        DeclareLaunchArgument("namespace", default_value="/"),
        ExecuteProcess(cmd=[BIN, "node", "matcher", "--once", *common], output="screen"),
        ExecuteProcess(cmd=[BIN, "node", "match-maker", "--policy", policy, *common], output="screen"),
        ExecuteProcess(cmd=[BIN, "node", "recorder", "--bags-dir", bags, *common], output="screen"),
        world,
        RegisterEventHandler(OnProcessExit(target_action=world, on_exit=[Shutdown()])),
    ])
