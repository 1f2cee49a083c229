"""The hands that ship with manyhands, registered by name."""

from __future__ import annotations

from manyhands.robots.registry import register_hand


def _customized(**kwargs):
    from manyhands.robots.customized import build_customized_hand

    return build_customized_hand(**kwargs)


def _allegro(**kwargs):
    from manyhands.robots.allegro import build_allegro

    return build_allegro(**kwargs)


def _svh(**kwargs):
    from manyhands.robots.svh import build_svh

    return build_svh(**kwargs)


def _adroit(**kwargs):
    from manyhands.robots.adroit import build_adroit

    return build_adroit(**kwargs)


def _shadow(**kwargs):
    from manyhands.robots.shadow import build_shadow

    return build_shadow(**kwargs)


def _xarm6_allegro(**kwargs):
    from manyhands.robots.xarm6 import build_xarm6_allegro

    return build_xarm6_allegro(**kwargs)


register_hand("customized", _customized)
register_hand("allegro", _allegro)
register_hand("svh", _svh)
register_hand("adroit", _adroit)
register_hand("shadow", _shadow)
register_hand("xarm6_allegro", _xarm6_allegro)
