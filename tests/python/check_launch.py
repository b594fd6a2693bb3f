"""Evaluates launch_scripts/ridematch_episode.launch.py the way `ros2 launch` would, without ROS.

usage: check_launch.py LAUNCH_FILE [name:=value ...]

The ROS 2 `launch` package cannot be installed here, so this gives the launch file minimal
stand-ins with `launch`'s semantics for what the file uses: DeclareLaunchArgument defaults,
`name:=value` overrides, LaunchConfiguration substitution, and ExecuteProcess command lists in
which a nested list is concatenated into one argument. Prints the command lines as JSON (one per
process, in launch order) and which process ends the launch.
"""
import importlib.util
import json
import sys
import types


class LaunchConfiguration:
    def __init__(self, name):
        self.name = name


class DeclareLaunchArgument:
    def __init__(self, name, default_value=None, **_):
        self.name, self.default_value = name, default_value


class ExecuteProcess:
    def __init__(self, cmd, **_):
        self.cmd = cmd


class Shutdown:
    pass


class OnProcessExit:
    def __init__(self, target_action, on_exit):
        self.target_action, self.on_exit = target_action, on_exit


class RegisterEventHandler:
    def __init__(self, handler):
        self.handler = handler


class LaunchDescription:
    def __init__(self, entities):
        self.entities = entities


def install_stand_ins():
    mods = {
        "launch": {"LaunchDescription": LaunchDescription},
        "launch.actions": {
            "DeclareLaunchArgument": DeclareLaunchArgument,
            "ExecuteProcess": ExecuteProcess,
            "RegisterEventHandler": RegisterEventHandler,
            "Shutdown": Shutdown,
        },
        "launch.event_handlers": {"OnProcessExit": OnProcessExit},
        "launch.substitutions": {"LaunchConfiguration": LaunchConfiguration},
    }
    for name, attrs in mods.items():
        m = types.ModuleType(name)
        m.__dict__.update(attrs)
        sys.modules[name] = m


def perform(value, config):
    """One command element: a string, a substitution, or a list of them concatenated."""
    if isinstance(value, str):
        return value
    if isinstance(value, LaunchConfiguration):
        if value.name not in config:
            raise SystemExit(f"launch configuration '{value.name}' is not declared")
        return config[value.name]
    if isinstance(value, (list, tuple)):
        return "".join(perform(v, config) for v in value)
    raise SystemExit(f"unsupported command element {value!r}")


def main():
    install_stand_ins()
    spec = importlib.util.spec_from_file_location("launch_file", sys.argv[1])
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    ld = module.generate_launch_description()
    config = {}
    for e in ld.entities:
        if isinstance(e, DeclareLaunchArgument):
            config[e.name] = e.default_value
    for arg in sys.argv[2:]:
        name, value = arg.split(":=", 1)
        if name not in config:
            raise SystemExit(f"unknown launch argument {name}")
        config[name] = value
    processes = [e for e in ld.entities if isinstance(e, ExecuteProcess)]
    ends = [
        processes.index(e.handler.target_action)
        for e in ld.entities
        if isinstance(e, RegisterEventHandler) and any(isinstance(x, Shutdown) for x in e.handler.on_exit)
    ]
    out = {"commands": [[perform(v, config) for v in p.cmd] for p in processes], "shutdown_on_exit_of": ends}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
