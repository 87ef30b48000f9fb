"""Where the files that ship with marl-sa are: in a source checkout, or inside an installed wheel.

A checkout keeps the BlueSky plugin in ``plugins/`` and the shipped policy in ``checkpoints/transformer-1-s0/``
(the design's layout); a wheel carries the same files as ``marl_sa/bluesky_plugins/`` and
``marl_sa/default_policy/`` (pyproject.toml maps one onto the other), so both work from any folder.
"""

from __future__ import annotations

from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent
_CHECKOUT = _PACKAGE.parent


def plugin_dir() -> Path:
    """The folder holding the MARLSA BlueSky plugin (``marlsa.py``)."""
    source = _CHECKOUT / "plugins"
    return source if (source / "marlsa.py").is_file() else _PACKAGE / "bluesky_plugins"


def default_policy() -> Path:
    """The shipped policy checkpoint, without suffix (``.safetensors`` and ``.json`` beside it): the recipe's
    seed 0, the first column of the README's results table."""
    source = _CHECKOUT / "checkpoints" / "transformer-1-s0" / "policy"
    return source if source.with_suffix(".safetensors").is_file() else _PACKAGE / "default_policy" / "policy"
