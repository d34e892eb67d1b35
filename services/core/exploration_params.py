"""The exploration core's parameters as plain values (no numba import, so configs and ``--help`` stay
light): the one place their defaults are written."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class ExplorationParams:
    """The paper's open constants (docs/design.md §4.12), each with the reason for its default."""

    delta_ob: float = 0.25
    """δ_ob, m: about the range noise of a consumer LiDAR plus the spacing a 0.25 m mesh needs."""
    c_range: float = 10.0
    """C_range, m: the range of the paper's LiDAR (Table 3), which the DQN is trained with; a
    deployed policy must see the same maps it learned on (raise it for mapping with a VLP-16)."""
    n: int = 32
    """azimuth bins: 11.25° each, enough to tell streets from buildings around the drone."""
    m: int = 16
    """Gall–Peters height bins: equal-area, so 16 rows give cells of equal solid angle."""
    a: float = 1.0
    """Eq. 1's unscaled reward per point (the paper's a; only the reward's scale)."""
    xi: float = 2.0
    """Eq. 1's regression factor ξ (the paper's example)."""
    delta_td: float = 10.0
    """Eq. 1's threshold distance δ_td, m (the paper's example: one point at 10 m = two at 20 m)."""
    c_col: float = -100.0
    """C_col (< 0): about 200 new points at 10 m, more than one 300-point scan of the paper's LiDAR
    can bring, so no scan pays for a collision."""
