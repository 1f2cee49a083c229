"""Fixtures shared by the test modules."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from manyhands.perception.hand_model_file import WHEEL_BUNDLE_SHA256, fetch_hand_model


@pytest.fixture(scope="session")
def hand_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """hand_landmarker.task built from the mediapipe 0.10.21 wheel, once per test run.

    ``$MANYHANDS_MEDIAPIPE_WHEEL`` may name a local copy of the wheel; otherwise it is
    downloaded from PyPI (``pip download``), as a user without Google's file would.
    """
    wheel = os.environ.get("MANYHANDS_MEDIAPIPE_WHEEL")
    cache = tmp_path_factory.mktemp("mediapipe_model")
    path, digest = fetch_hand_model(cache, source="wheel", wheel=Path(wheel) if wheel else None)
    assert digest == WHEEL_BUNDLE_SHA256
    return path
