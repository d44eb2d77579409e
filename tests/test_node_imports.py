"""Nodes start fast: each ``nsblab node KIND`` imports only what its node needs (issue #19).

A restarted controller must answer its next pose set within a second, and importing SciPy,
matplotlib or the monitor's terminal UI costs a node tenths of a second each. Each kind's imports
(the command-line entry, the node runtime, its node module) run in a fresh interpreter, and the
modules it must not pull in are looked up in its ``sys.modules``. The time itself is measured
by ``bench/system.py --startup``.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

NOT_FOR_ANY_NODE = ("matplotlib", "textual", "rich", "mcap")
NODES = {
    # The paper's team is small: its tasks solve their own Gram matrices, the sparse LU and
    # the k-d tree are for large teams and import SciPy when first used.
    "controller": ("nsblab.controller.node", (*NOT_FOR_ANY_NODE, "scipy", "cv2")),
    "driver": ("nsblab.driver.node", (*NOT_FOR_ANY_NODE, "scipy", "cv2")),
    "vision": ("nsblab.vision.node", (*NOT_FOR_ANY_NODE, "scipy.sparse")),
    "emulator": ("nsblab.sim_backend.node", NOT_FOR_ANY_NODE),
}
IMPORTS = (
    "import json, sys\n"
    "import nsblab.cli\n"
    "nsblab.cli.build_parser('node')\n"
    "import nsblab.system.runtime, nsblab.system.nodes, {module}\n"
    "print(json.dumps(sorted(sys.modules)))"
)


@pytest.mark.parametrize("kind", sorted(NODES))
def test_a_node_imports_only_what_it_needs(kind: str) -> None:
    module, unwanted = NODES[kind]
    out = subprocess.run(
        [sys.executable, "-c", IMPORTS.format(module=module)],
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    ).stdout
    loaded = set(json.loads(out))
    assert module in loaded
    assert not [m for m in unwanted if m in loaded], f"nsblab node {kind} imports them at start"
