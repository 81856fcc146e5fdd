"""The shipped params files (``--params-file`` templates), generated from the config schemas.

Each node's dataclasses hold the one default of every setting (``dp_model.settings``); the
YAML files under ``dp_*/config/`` are derived from them, never read as defaults.
``python -m dp_bringup.params_files`` rewrites them; ``--check`` exits 1 if one is stale
(a test runs the check).
"""

from __future__ import annotations

import argparse
import sys
from importlib import resources
from pathlib import Path

from dp_model.settings import params_yaml_text


def shipped() -> list[tuple[Path, str, list[type], str]]:
    """(file, node name, config classes, header) of every generated params file."""
    from dp_estimator.estimator import EstimatorConfig
    from dp_estimator.node import EstimatorNodeConfig
    from dp_hardware_bridge.cloudpendulum import BridgeConfig
    from dp_hardware_bridge.cloudpendulum_node import BridgeNodeConfig
    from dp_hardware_bridge.sim_node import SimNodeConfig
    from dp_hardware_bridge.sim_plant import SimPlantConfig
    from dp_hardware_bridge.supervisor import SupervisorConfig
    from dp_reference.node import ReferenceServerConfig

    def path(pkg: str, name: str) -> Path:
        return Path(str(resources.files(pkg) / "config" / name))

    return [
        (path("dp_estimator", "estimator.yaml"), "estimator", [EstimatorConfig, EstimatorNodeConfig], ""),
        (path("dp_hardware_bridge", "supervisor.yaml"), "safety_supervisor", [SupervisorConfig], ""),
        (path("dp_hardware_bridge", "sim_plant.yaml"), "sim_plant", [SimPlantConfig, SimNodeConfig], ""),
        (path("dp_hardware_bridge", "cloudpendulum.yaml"), "cloudpendulum_bridge",
         [BridgeConfig, BridgeNodeConfig],
         "The user token is NOT a parameter: $CLOUDPENDULUM_TOKEN or token_file."),
        (path("dp_reference", "reference_server.yaml"), "reference_server", [ReferenceServerConfig], ""),
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dp_bringup.params_files", description=__doc__)
    ap.add_argument("--check", action="store_true", help="only report stale files (exit 1)")
    args = ap.parse_args(argv)
    stale = []
    for p, node, classes, header in shipped():
        text = params_yaml_text(node, classes, header)
        if p.is_file() and p.read_text() == text:
            continue
        stale.append(p)
        if not args.check:
            p.write_text(text)
            print(f"wrote {p}")
    if args.check and stale:
        print("stale (run python -m dp_bringup.params_files): " + ", ".join(map(str, stale)))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
