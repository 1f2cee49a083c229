"""The paper's Table II: success rate (%) of RL (TRPO) and DAPG, mean and std over three seeds.

From Qin, Su, Wang, "From One Hand to Multiple Hands", Table II (simulation, Sec. VII-B; the
Schunk column is the ``svh`` hand here). Copied into docs/learning/README.md too.
"""

from __future__ import annotations

# task -> hand -> algo -> (mean, std), in %.
PAPER_TABLE_II: dict[str, dict[str, dict[str, tuple[float, float]]]] = {
    "relocate-tomato_soup_can": {
        "svh": {"trpo": (45.3, 4.0), "dapg": (85.0, 12.3)},
        "adroit": {"trpo": (41.7, 30.3), "dapg": (95.0, 3.0)},
        "allegro": {"trpo": (0.0, 0.0), "dapg": (59.7, 21.3)},
    },
    "relocate-potted_meat_can": {
        "svh": {"trpo": (6.7, 6.3), "dapg": (41.0, 20.3)},
        "adroit": {"trpo": (0.0, 0.0), "dapg": (53.3, 37.7)},
        "allegro": {"trpo": (4.3, 3.7), "dapg": (38.3, 21.7)},
    },
    "relocate-mustard_bottle": {
        "svh": {"trpo": (44.0, 20.0), "dapg": (75.3, 24.7)},
        "adroit": {"trpo": (0.0, 0.0), "dapg": (0.0, 0.0)},
        "allegro": {"trpo": (36.3, 15.3), "dapg": (49.7, 18.3)},
    },
    "flip": {
        "svh": {"trpo": (48.0, 4.3), "dapg": (77.3, 5.0)},
        "adroit": {"trpo": (28.7, 17.7), "dapg": (54.7, 15.3)},
        "allegro": {"trpo": (33.7, 15.0), "dapg": (51.3, 34.7)},
    },
    "door": {
        "svh": {"trpo": (55.0, 14.3), "dapg": (69.0, 7.7)},
        "adroit": {"trpo": (58.3, 21.7), "dapg": (78.0, 19.7)},
        "allegro": {"trpo": (69.3, 38.0), "dapg": (64.7, 14.7)},
    },
}


def paper_value(task: str, hand: str, algo: str) -> tuple[float, float] | None:
    """The paper's (mean, std) for a cell and algorithm, or None where Table II has no such entry."""
    return PAPER_TABLE_II.get(task, {}).get(hand, {}).get(algo)
