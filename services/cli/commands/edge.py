"""Run the system with an edge for its plant: ``twinsync edge opcua --config RUN.toml``.

The proxy, twin and evaluator run as ``twinsync up`` runs them; the plant's place is the edge's
(:mod:`twinsync.services.edge.opcua`): the OPC UA server of the run's ``[edge.opcua]`` (endpoint, node ids, security,
user) -- a PLC, or the simulated plant of ``twinsync up --plant-opcua`` -- is probed first (an unreachable endpoint,
an unknown node id, a node of the wrong type or unit, a certificate refused: one line, exit 2, nothing started), then
its nodes are subscribed to and published as the run's uplink (and truth, when the server has it), each sample
stamped with k and t from its source timestamp. The run's MCAP log is the same as a native run's. Exit 3: the run is
incomplete (e.g. the server went away for longer than ``give_up_s``).
"""

from __future__ import annotations

import argparse

from twinsync.services.cli.commands import up

EDGES = ("opcua",)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("kind", choices=EDGES, help="opcua: an OPC UA server's nodes ([edge.opcua] in --config)")
    up.add_arguments(p)


def run(args: argparse.Namespace) -> int:
    return up.run(args, edge=args.kind)
