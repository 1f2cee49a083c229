"""A recording killed with SIGKILL mid-episode keeps all but (at most) its last second."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from manyhands.data.recording import read_episode

RATE_HZ = 50  # control steps per second of the child's live loop

CHILD = textwrap.dedent(f"""
    import sys, time
    import numpy as np
    from manyhands.data.recording import STEP_FIELDS, EpisodeMetadata, EpisodeWriter

    writer = EpisodeWriter(sys.argv[1], EpisodeMetadata(task="manyhands/Relocate-v0", seed=3,
                                                        timestep={1 / RATE_HZ}))
    start = time.monotonic()
    for i in range(100_000):
        row = {{name: np.full(shape, float(i)) if shape else float(i)
               for name, (shape, kind, _) in STEP_FIELDS.items() if kind == "f" and shape is not None}}
        row.update({{name: i % 2 == 0 for name, (_, kind, _) in STEP_FIELDS.items() if kind == "b"}})
        row.update(state=np.full(400, float(i)), joint_targets=np.full(30, float(i)))
        writer.append(row)
        print(i + 1, flush=True)  # steps written so far, for the parent
        time.sleep(max(0.0, start + (i + 1) / {RATE_HZ} - time.monotonic()))  # a live loop's pace
""")


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")
def test_kill_9_mid_episode_loses_at_most_the_last_second(tmp_path: Path) -> None:
    path = tmp_path / "episode_0000_seed3.h5"
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, text=True,
                             env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert child.stdout is not None
    reported, first_step = 0, None
    try:
        for line in child.stdout:
            reported = int(line)
            first_step = first_step or time.monotonic()
            if time.monotonic() - first_step > 2.0:  # two seconds into the episode
                break
    finally:
        child.send_signal(signal.SIGKILL)
        rest = child.stdout.read().split()  # what it printed before the signal landed
        child.wait(10)
    reported = int(rest[-1]) if rest else reported
    assert child.returncode == -signal.SIGKILL and reported >= 1.5 * RATE_HZ

    partial = tmp_path / "episode_0000_seed3.partial.h5"
    assert partial.is_file() and not path.exists()
    episode = read_episode(partial, allow_partial=True)
    # All but the last second of what the child had written; never a step it had not.
    assert reported - RATE_HZ <= episode.n_steps <= reported + 1, (episode.n_steps, reported)
    assert not episode.complete and episode.metadata.seed == 3
    np.testing.assert_array_equal(episode["state"][:, 0], np.arange(episode.n_steps))
    np.testing.assert_array_equal(episode["success"], np.arange(episode.n_steps) % 2 == 0)
