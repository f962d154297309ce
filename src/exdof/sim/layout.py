"""The floor plan of a world as plain data (no MuJoCo): rectangles and the layout that
:func:`exdof.sim.worlds.build_layout` makes, that :func:`~exdof.sim.worlds.build_spec` turns into
an MjSpec and that robots plan against (:class:`exdof.sim.wheeled.FreeSpace`).

World frame: z up, the floor at z = 0, metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["Layout", "Rect"]


@dataclass(frozen=True)
class Rect:
    """An axis-aligned rectangle on the floor, metres."""

    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def center(self) -> tuple[float, float]:
        return (0.5 * (self.x0 + self.x1), 0.5 * (self.y0 + self.y1))

    def grow(self, d: float) -> Rect:
        return Rect(self.x0 - d, self.y0 - d, self.x1 + d, self.y1 + d)

    def overlaps(self, other: Rect) -> bool:
        return self.x0 < other.x1 and other.x0 < self.x1 and self.y0 < other.y1 and other.y0 < self.y1

    def contains(self, x: float, y: float) -> bool:
        return self.x0 <= x <= self.x1 and self.y0 <= y <= self.y1


@dataclass
class Layout:
    """What a world is made of, before it becomes an MjSpec; also what robots plan against.

    Attributes:
        rooms: the rooms' interior floor rectangles.
        height: ceiling height, m.
        doorways: ``(x, y, axis)`` centres of the openings in shared walls (axis ``"x"``: the
            wall runs along x).
        obstacles: floor footprints of walls and furniture (for the wheeled robot and for free
            space queries), metres; complete when :func:`~exdof.sim.worlds.build_layout`
            returns (building the MjSpec adds none).
        desk: the desk's top rectangle and height in arm and heldout worlds, else ``None``.
        arm_base: ``(x, y, z, yaw)`` of the arm's base on the desk, or ``None``.
    """

    name: str
    rooms: list[Rect]
    height: float
    doorways: list[tuple[float, float, str]] = field(default_factory=list)
    obstacles: list[Rect] = field(default_factory=list)
    desk: tuple[Rect, float] | None = None
    arm_base: tuple[float, float, float, float] | None = None
    furniture: list[tuple[str, Rect, float]] = field(default_factory=list)
