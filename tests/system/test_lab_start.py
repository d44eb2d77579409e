"""An emulated lab that does not come up leaves nothing running (real node processes)."""

from __future__ import annotations

import pytest

from nsblab.errors import UserError
from nsblab.system.lab import EmulatedLab

pytestmark = pytest.mark.slow  # node processes


def test_a_lab_whose_node_fails_at_start_stops_every_node(tmp_path):
    lab = EmulatedLab(
        tmp_path,
        "paper",
        nodes=("emulator", "controller"),
        node_args={"controller": ["--robots", "99"]},
    )
    with pytest.raises(UserError, match="99"), lab:
        pytest.fail("the lab came up with a controller for a robot it does not have")
    children = [c.process for c in lab.supervisor.children]
    assert children and all(p is None or p.poll() is not None for p in children)
