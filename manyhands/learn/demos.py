"""Demonstrations for BC and DAPG: a local Minari dataset, or an NPZ / HDF5 file of observations and actions.

Accepted sources (:func:`load_demos`):

* a Minari dataset id (``minari.load_dataset(id)``, local only, never downloaded;
  set ``MINARI_DATASETS_PATH`` to choose where datasets live);
* ``*.npz``: arrays ``observations`` (N, obs_dim) and ``actions`` (N, act_dim), and
  either ``episode_lengths`` (E,) or ``episode_starts`` (N,) booleans; without them
  the whole file is one episode (loaded with ``allow_pickle=False``);
* ``*.h5`` / ``*.hdf5``: the same datasets at the root, or one group per episode
  holding ``observations`` and ``actions`` (groups sorted by name);
* ``lerobot:DIR``: a LeRobotDataset v3.0 folder (``manyhands export lerobot``), its
  ``observation.vector`` (else ``observation.state``) and ``action`` features
  (:func:`manyhands.data.lerobot_import.load_demos`; needs the ``lerobot`` extra).

Observations one longer than the actions (Minari stores the final state) are cut
to the actions' length. :func:`check_spaces` refuses demos whose shapes do not
match the env's spaces, and actions outside the action space.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from manyhands.errors import UserError

LEROBOT_PREFIX = "lerobot:"


@dataclass
class Demos:
    """Demonstration episodes as (observations, actions) pairs of equal length."""

    episodes: list[tuple[np.ndarray, np.ndarray]]
    """per episode: (T, obs_dim) float32 observations, (T, act_dim) float32 actions"""
    source: str = ""
    """where they were loaded from"""

    def __len__(self) -> int:
        return len(self.episodes)

    @property
    def obs(self) -> np.ndarray:
        """Every observation, episodes concatenated."""
        return np.concatenate([o for o, _ in self.episodes])

    @property
    def actions(self) -> np.ndarray:
        """Every action, episodes concatenated."""
        return np.concatenate([a for _, a in self.episodes])

    def subset(self, n: int | None) -> Demos:
        """The first ``n`` episodes (all when ``n`` is None); for the num-demos ablation."""
        if n is None:
            return self
        if not 0 < n <= len(self.episodes):
            raise UserError(f"asked for {n} demos, the dataset has {len(self.episodes)}")
        return Demos(self.episodes[:n], f"{self.source}[:{n}]")

    def with_parts_held(self, parts: list[slice]) -> Demos:
        """The same demos with the observation entries in ``parts`` held at each episode's first frame."""
        episodes = []
        for obs, actions in self.episodes:
            held = obs.copy()
            for part in parts:
                held[:, part] = obs[0, part]
            episodes.append((held, actions))
        return Demos(episodes, self.source)


def _episode(obs: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One episode as float32 2-D arrays of equal length."""
    obs = np.asarray(obs, dtype=np.float32).reshape(len(obs), -1)
    actions = np.asarray(actions, dtype=np.float32).reshape(len(actions), -1)
    if len(obs) == len(actions) + 1:
        obs = obs[:-1]
    if len(obs) != len(actions):
        raise UserError(f"an episode has {len(obs)} observations for {len(actions)} actions")
    return obs, actions


def _split_flat(obs: np.ndarray, actions: np.ndarray, lengths: np.ndarray | None,
                starts: np.ndarray | None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Cut flat arrays into episodes by lengths or start flags."""
    if lengths is None and starts is not None:
        begin = np.flatnonzero(np.asarray(starts, dtype=bool))
        if begin.size == 0 or begin[0] != 0:
            begin = np.concatenate([[0], begin])
        lengths = np.diff(np.append(begin, len(actions)))
    if lengths is None:
        lengths = np.array([len(actions)])
    lengths = np.asarray(lengths, dtype=int)
    if lengths.sum() != len(actions) or len(obs) != len(actions):
        raise UserError("episode lengths must add up to the number of (observation, action) rows")
    ends = np.cumsum(lengths)
    return [_episode(obs[e - n:e], actions[e - n:e]) for n, e in zip(lengths, ends)]


def _load_npz(path: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """Episodes of an NPZ file."""
    with np.load(path, allow_pickle=False) as data:
        return _split_flat(data["observations"], data["actions"],
                           data.get("episode_lengths"), data.get("episode_starts"))


def _load_hdf5(path: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """Episodes of an HDF5 file (flat datasets at the root, or one group per episode)."""
    import h5py

    with h5py.File(path, "r") as f:
        if "observations" in f and "actions" in f:
            return _split_flat(f["observations"][()], f["actions"][()],
                               f["episode_lengths"][()] if "episode_lengths" in f else None,
                               f["episode_starts"][()] if "episode_starts" in f else None)
        groups = sorted(k for k in f if isinstance(f[k], h5py.Group) and "actions" in f[k])
        if not groups:
            raise UserError(f"{path}: no observations/actions datasets and no episode groups")
        return [_episode(f[g]["observations"][()], f[g]["actions"][()]) for g in groups]


def _load_minari(dataset_id: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """Episodes of a local Minari dataset (flat Box observations only)."""
    import minari

    try:
        dataset = minari.load_dataset(dataset_id, download=False)
    except (FileNotFoundError, ValueError) as exc:  # minari's "not found locally" / a malformed id
        raise UserError(f"--demos {dataset_id}: not a file and no local Minari dataset of that id "
                        f"({' '.join(str(exc).split())})") from None
    episodes = []
    for ep in dataset.iterate_episodes():
        if isinstance(ep.observations, dict):
            # ValueError (not TypeError): the CLI reports it as a bad dataset, like the other checks.
            raise UserError(f"{dataset_id}: dict observations are not supported (flatten them first)")
        episodes.append(_episode(ep.observations, ep.actions))
    return episodes


def _load_lerobot(folder: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """Episodes of a LeRobotDataset folder."""
    import importlib.util

    from manyhands.data.lerobot_import import load_demos as lerobot_demos

    if importlib.util.find_spec("pyarrow") is None:
        raise UserError(f"--demos {LEROBOT_PREFIX}{folder} needs pyarrow: pip install 'manyhands[lerobot]'")
    if not folder:
        raise UserError(f"--demos {LEROBOT_PREFIX}DIR: give the dataset folder after the prefix")
    return [_episode(obs, actions) for obs, actions in lerobot_demos(folder)]


def load_demos(source: str | Path, num: int | None = None) -> Demos:
    """Load demonstrations from a file or a local Minari dataset id; the first ``num`` episodes if given."""
    path = Path(source)
    if str(source).startswith(LEROBOT_PREFIX):
        episodes = _load_lerobot(str(source)[len(LEROBOT_PREFIX):])
    elif path.suffix in (".npz", ".h5", ".hdf5"):
        if not path.is_file():
            raise UserError(f"--demos {path}: no such file")
        try:
            episodes = _load_npz(path) if path.suffix == ".npz" else _load_hdf5(path)
        except UserError as exc:
            raise UserError(f"{path}: {exc}") from None
        # What a text file, a truncated archive or a missing dataset raises: the file is the problem.
        except (OSError, KeyError, ValueError, TypeError, zipfile.BadZipFile, EOFError) as exc:
            kind = "NPZ" if path.suffix == ".npz" else "HDF5"
            raise UserError(f"{path}: not a readable {kind} file of demos ({' '.join(str(exc).split())})") from None
    elif path.exists():
        raise UserError(f"{path}: demos must be .npz, .h5/.hdf5 or a Minari dataset id")
    else:
        episodes = _load_minari(str(source))
    if not episodes:
        raise UserError(f"{source}: no episodes")
    return Demos(episodes, str(source)).subset(num)


def check_spaces(demos: Demos, observation_space, action_space) -> None:
    """Raise ValueError unless the demos' observations and actions fit the env's spaces."""
    obs_dim = int(np.prod(observation_space.shape))
    act_dim = int(np.prod(action_space.shape))
    obs, actions = demos.obs, demos.actions
    if obs.shape[1] != obs_dim or actions.shape[1] != act_dim:
        raise UserError(f"demos have observations of size {obs.shape[1]} and actions of size {actions.shape[1]}; "
                         f"the env has {obs_dim} and {act_dim}")
    low, high = np.asarray(action_space.low).ravel(), np.asarray(action_space.high).ravel()
    tol = 1e-4 * np.maximum(1.0, np.abs(np.concatenate([low, high])).max())
    if (actions < low - tol).any() or (actions > high + tol).any():
        raise UserError("demo actions leave the env's action space (are they normalized to [-1, 1]?)")
    if not np.isfinite(obs).all() or not np.isfinite(actions).all():
        raise UserError("demos contain NaN or inf")


def save_npz(path: str | Path, demos: Demos) -> None:
    """Write demos in the NPZ layout :func:`load_demos` reads."""
    np.savez_compressed(path, observations=demos.obs, actions=demos.actions,
                        episode_lengths=np.array([len(a) for _, a in demos.episodes]))
