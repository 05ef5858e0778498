"""Track geometry for the ride simulator: straights, constant-radius arcs, clothoids.

A track is one lap described along the horizontal arc length s (m) of the tyre contact
path. Curvature kappa (1/m, positive for a LEFT turn, i.e. positive yaw rate), road bank
(rad, cross-slope in the roll convention: positive when the road's right side is lower)
and grade (dz/ds, positive uphill) are given at nodes and vary linearly in s between nodes,
so a segment with different end curvatures is a clothoid (curvature linear in arc length).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Track:
    """One lap of road plus the riding limits used for the speed profile (SI units)."""

    name: str
    s: np.ndarray  # m, node arc lengths, starts at 0, non-decreasing
    kappa: np.ndarray  # 1/m, path curvature at the nodes (left turn > 0)
    bank: np.ndarray  # rad, road cross-slope at the nodes (roll convention)
    grade_s: np.ndarray  # m, grade node arc lengths
    grade: np.ndarray  # dz/ds at the grade nodes
    stops: tuple[tuple[float, float], ...] = ()  # (s in m, dwell in s) full stops within the lap
    v_top: float = 60.0  # m/s top speed
    a_lat_max: float = 9.0  # m/s^2 lateral-acceleration limit (sets the corner speeds)
    a_acc_max: float = 5.0  # m/s^2 traction limit at low speed
    a_brk_max: float = 9.0  # m/s^2 braking limit (positive number)
    meta: dict = field(default_factory=dict)

    @property
    def length(self) -> float:
        """Lap length along the horizontal contact path, m."""
        return float(self.s[-1])


class _Builder:
    """Appends segments; each segment ends at given curvature and bank values."""

    def __init__(self) -> None:
        self.s = [0.0]
        self.k = [0.0]
        self.b = [0.0]

    def seg(self, length: float, k_end: float, bank_end_deg: float | None = None) -> _Builder:
        if length <= 0:
            raise ValueError("segment length must be positive")
        self.s.append(self.s[-1] + length)
        self.k.append(k_end)
        self.b.append(self.b[-1] if bank_end_deg is None else math.radians(bank_end_deg))
        return self

    def straight(self, length: float) -> _Builder:
        return self.seg(length, 0.0, None)

    def hold(self, length: float) -> _Builder:
        """Keep the current curvature and bank (an arc if the curvature is not zero)."""
        return self.seg(length, self.k[-1], None)

    def corner(self, radius: float, angle_deg: float, left: bool, l_in: float, l_out: float,
               bank_deg: float = 0.0, bank_out_deg: float = 0.0) -> _Builder:
        """Clothoid in, constant-radius arc, clothoid out; total heading change angle_deg.

        The bank goes to bank_deg along the entry clothoid and to bank_out_deg (the road's
        cross-fall on the next straight) along the exit clothoid.
        """
        kap = (1.0 if left else -1.0) / radius
        arc = math.radians(angle_deg) * radius - 0.5 * (l_in + l_out)
        if arc < 0.5:
            raise ValueError(f"corner R={radius} angle={angle_deg}: clothoids too long")
        self.seg(l_in, kap, bank_deg).hold(arc)
        return self.seg(l_out, 0.0, bank_out_deg)

    def build(self, name: str, grade_nodes: list[tuple[float, float]] | None = None,
              **limits: float | tuple) -> Track:
        s = np.asarray(self.s, dtype=float)
        if grade_nodes is None:
            grade_nodes = [(0.0, 0.0), (s[-1], 0.0)]
        if grade_nodes[0][0] > 0.0:
            grade_nodes = [(0.0, 0.0), *grade_nodes]
        gs = np.array([g[0] for g in grade_nodes], dtype=float)
        gv = np.array([g[1] for g in grade_nodes], dtype=float)
        if gs[0] != 0.0 or abs(gs[-1] - s[-1]) > 1e-9 or np.any(np.diff(gs) < 0):
            raise ValueError("grade nodes must span the lap")
        return Track(name=name, s=s, kappa=np.asarray(self.k, float), bank=np.asarray(self.b, float),
                     grade_s=gs, grade=gv, **limits)


def _hill(start: float, ramp: float, hold: float, grade: float) -> list[tuple[float, float]]:
    """Grade nodes of one hill: up at +grade then down at -grade, net elevation change zero."""
    p = start
    out = [(p, 0.0)]
    for g in (grade, -grade):
        out += [(p + ramp, g), (p + ramp + hold, g), (p + 2 * ramp + hold, 0.0)]
        p += 2 * ramp + hold
    return out


def circuit() -> Track:
    """Race circuit (~3.9 km): long straight, hairpins, fast sweepers, a chicane, a crest."""
    b = _Builder()
    b.straight(700)  # main straight (start from rest at s = 0)
    b.corner(28, 95, left=False, l_in=30, l_out=35)  # T1, hard braking from top speed
    b.straight(260)
    b.corner(110, 60, left=True, l_in=45, l_out=45)  # fast left
    b.straight(180)
    # chicane right-left with a direct clothoid between the two arcs
    b.seg(40, -1 / 40).hold(8).seg(60, 1 / 40).hold(8).seg(40, 0.0)
    b.straight(420)
    b.corner(20, 165, left=True, l_in=35, l_out=30)  # slow hairpin
    b.straight(330)
    b.corner(220, 50, left=False, l_in=60, l_out=60)  # very fast right
    b.straight(200)
    b.corner(55, 85, left=False, l_in=35, l_out=35)
    b.straight(300)
    b.corner(75, 80, left=True, l_in=40, l_out=40)
    b.straight(120)
    b.corner(45, 110, left=False, l_in=30, l_out=40)
    b.straight(250)
    length = b.s[-1]
    grade = _hill(1500.0, 60.0, 120.0, 0.03) + [(length, 0.0)]
    return b.build("circuit", grade, v_top=75.0, a_lat_max=10.5, a_acc_max=5.0, a_brk_max=9.0)


def banked() -> Track:
    """Country road: hills with +-6 % grade and corners banked +-5 deg (with and against)."""
    b = _Builder()
    b.straight(250)
    b.corner(90, 70, left=True, l_in=40, l_out=40, bank_deg=-5.0)  # banked into the turn
    b.straight(150)
    b.corner(120, 60, left=False, l_in=40, l_out=40, bank_deg=5.0)  # banked into the turn
    b.straight(200)
    b.corner(70, 80, left=True, l_in=35, l_out=35, bank_deg=4.0)  # adverse camber
    b.straight(120)
    b.corner(100, 90, left=False, l_in=40, l_out=40, bank_deg=-3.0)  # adverse camber
    b.straight(150)
    b.seg(60, 0.0, 5.0).hold(120).seg(60, 0.0, 0.0)  # straight with a cross-slope
    b.corner(60, 100, left=True, l_in=30, l_out=30, bank_deg=-5.0)
    b.straight(220)
    length = b.s[-1]
    grade = _hill(120.0, 70.0, 150.0, 0.06) + _hill(1150.0, 60.0, 120.0, -0.06) + [(length, 0.0)]
    return b.build("banked", grade, v_top=30.0, a_lat_max=6.0, a_acc_max=3.5, a_brk_max=7.0)


def slalom() -> Track:
    """Run-up, ten alternating short arcs with direct clothoid transitions, run-out."""
    b = _Builder()
    b.straight(160)
    radius = 32.0
    b.seg(15, 1 / radius).hold(8)
    sign = -1.0
    for _ in range(9):
        b.seg(30, sign / radius).hold(8)
        sign = -sign
    b.seg(15, 0.0)
    b.straight(140)
    return b.build("slalom", None, v_top=18.0, a_lat_max=7.5, a_acc_max=4.0, a_brk_max=6.0)


def urban() -> Track:
    """Stop-and-go town blocks: straights, right-angle turns at low speed, full stops."""
    b = _Builder()
    stops = []
    plan = [(150, True, True, 4.0), (110, False, False, 0.0), (180, True, True, 6.0),
            (90, True, False, 0.0), (130, False, True, 3.0), (160, False, False, 0.0)]
    for straight, left, stop, dwell in plan:
        b.straight(straight)
        if stop:
            stops.append((b.s[-1] - 2.0, dwell))  # stop line just before the junction
        b.corner(11.0, 90, left=left, l_in=7, l_out=7)
    b.straight(60)
    return b.build("urban", None, stops=tuple(stops), v_top=14.0, a_lat_max=3.5, a_acc_max=3.0,
                   a_brk_max=4.5)


# the cross-fall of a two-lane road on the straights, riding on the right-hand lane: 2.5 %
# falling to the right edge (right side lower: positive bank in the roll convention)
_CROSS_FALL_DEG = math.degrees(math.atan(0.025))


def mountain() -> Track:
    """Mountain pass at road pace (12-25 m/s): 9 % climbs and descents of 30-60 s, hairpins,
    corners banked into the turn and against it (adverse camber), crowned straights with a
    2.5 % cross-fall, crests and dips, braking before the corners and two stops.

    Grade nodes are placed on the horizontal arc length; the lap's net climb is zero.
    """
    cf = _CROSS_FALL_DEG
    b = _Builder()
    b.seg(40, 0.0, cf).straight(140)  # valley road, flat
    b.corner(80, 50, left=True, l_in=30, l_out=30, bank_deg=-4.0, bank_out_deg=cf)  # into the turn
    b.straight(120)  # the climb starts (sag at s ~ 230)
    b.corner(12, 170, left=False, l_in=12, l_out=12, bank_deg=5.0, bank_out_deg=cf)  # hairpin on the climb
    b.straight(130)
    b.corner(14, 175, left=True, l_in=12, l_out=12, bank_deg=-3.0, bank_out_deg=cf)  # hairpin
    b.straight(150)
    b.corner(60, 70, left=False, l_in=30, l_out=30, bank_deg=-4.0, bank_out_deg=cf)  # adverse camber
    b.straight(110)
    b.corner(120, 45, left=True, l_in=35, l_out=35, bank_deg=3.0, bank_out_deg=cf)  # adverse, near the crest
    b.straight(160)  # crest, then the junction (stop) at the top
    b.corner(50, 90, left=False, l_in=25, l_out=25, bank_deg=6.0, bank_out_deg=cf)  # into the turn, descent
    b.straight(170)
    b.corner(70, 80, left=True, l_in=30, l_out=30, bank_deg=-5.0, bank_out_deg=cf)
    b.straight(120)
    b.corner(45, 100, left=False, l_in=25, l_out=25, bank_deg=-3.0, bank_out_deg=cf)  # adverse camber
    b.straight(200)  # dip at the bottom of the descent
    b.corner(13, 165, left=True, l_in=12, l_out=12, bank_deg=-4.0, bank_out_deg=cf)  # hairpin
    b.straight(160)
    b.corner(90, 60, left=False, l_in=35, l_out=35, bank_deg=4.0, bank_out_deg=cf)
    b.straight(180)
    b.corner(150, 45, left=True, l_in=40, l_out=40, bank_deg=-3.0, bank_out_deg=cf)  # fast, into the turn
    b.straight(260)  # second descent
    b.corner(35, 90, left=False, l_in=20, l_out=20, bank_deg=5.0, bank_out_deg=0.0)
    b.straight(150)
    length = b.s[-1]
    grade = [(0.0, 0.0), (200.0, 0.0), (260.0, 0.07), (330.0, 0.09),  # sag, then the long climb
             (980.0, 0.09), (1060.0, -0.03),  # crest
             (1240.0, -0.03), (1300.0, -0.09),  # the stop at the top is on a 3 % slope
             (1880.0, -0.09), (1940.0, 0.08),  # long descent, dip at the bottom
             (2200.0, 0.08), (2260.0, -0.02),  # short climb, crest
             (2400.0, -0.02), (2450.0, -0.085), (2710.0, -0.085), (2760.0, 0.0),  # second descent, a stop
             (length, 0.0)]  # net climb over the lap: 0.1 m
    stops = ((1180.0, 4.0), (2560.0, 3.0))
    return b.build("mountain", grade, stops=stops, v_top=25.0, a_lat_max=4.5, a_acc_max=3.0, a_brk_max=5.0)


def race() -> Track:
    """Misano-like race circuit (~4.2 km, 16 corners, clockwise) at race pace: a 560 m main
    straight to ~70 m/s, hard braking (11 m/s^2) into hairpins, fast sweepers, lean up to ~58 deg
    (the lean balance adds the tyre-width term to atan(a_lat / g), so a_lat_max is below the
    thin-tyre 16 m/s^2). Flat but for a gentle 2 % rise and fall on the back of the lap.
    """
    b = _Builder()
    b.straight(560)  # main straight (start from rest at s = 0)
    b.corner(40, 80, left=False, l_in=25, l_out=15)  # T1, hard braking from top speed
    b.corner(35, 70, left=True, l_in=15, l_out=25)  # T2, the chicane's left
    b.straight(110)
    b.corner(55, 80, left=False, l_in=30, l_out=30)  # T3
    b.straight(180)
    b.corner(16, 140, left=False, l_in=15, l_out=15)  # T4, slow hairpin
    b.straight(170)
    b.corner(70, 60, left=True, l_in=35, l_out=35)  # T5
    b.straight(80)
    b.corner(30, 90, left=False, l_in=20, l_out=20)  # T6
    b.straight(260)
    b.corner(90, 45, left=True, l_in=35, l_out=35)  # T7, fast kink
    b.straight(130)
    b.corner(25, 140, left=True, l_in=20, l_out=20)  # T8, hairpin
    b.straight(100)
    b.corner(45, 60, left=False, l_in=25, l_out=25)  # T9
    b.straight(130)
    b.corner(180, 60, left=False, l_in=60, l_out=60)  # T10, fast sweeper
    b.straight(230)
    b.corner(300, 35, left=False, l_in=60, l_out=60)  # T11, flat-out kink
    b.straight(160)
    b.corner(22, 100, left=True, l_in=20, l_out=20)  # T12
    b.straight(90)
    b.corner(60, 60, left=False, l_in=30, l_out=30)  # T13
    b.straight(100)
    b.corner(20, 120, left=False, l_in=20, l_out=20)  # T14, hairpin
    b.straight(120)
    b.corner(50, 70, left=True, l_in=25, l_out=25)  # T15
    b.corner(40, 70, left=False, l_in=25, l_out=25)  # T16, onto the main straight
    b.straight(160)
    length = b.s[-1]
    grade = [(0.0, 0.0), (1900.0, 0.0), (1960.0, 0.02), (2200.0, 0.02), (2260.0, -0.02), (2500.0, -0.02),
             (2560.0, 0.0), (length, 0.0)]
    return b.build("race", grade, v_top=90.0, a_lat_max=12.8, a_acc_max=9.0, a_brk_max=11.0)


TRACKS = {"circuit": circuit, "banked": banked, "slalom": slalom, "urban": urban, "mountain": mountain,
          "race": race}
