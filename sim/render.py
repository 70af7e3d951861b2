"""pygame drawing of the urban world: roads, blocks, lanes, obstacles, the car and its rays.

Kept apart from the physics (as highway-env keeps graphics.py apart from its
kinematics): importing this module is the only way echodrive imports pygame.
"""

from __future__ import annotations

import math
import os

import numpy as np

from echodrive.errors import ConfigError
from echodrive.layout import NO_ECHO_M, sensor_angles_rad
from echodrive.sim.scenario import ScenarioConfig
from echodrive.sim.world import WorldGeometry, block_polygons, lane_routes

try:
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    import pygame
except ImportError as exc:  # pragma: no cover - depends on the install
    raise ConfigError("drawing needs pygame: pip install 'echodrive[sim]'") from exc

SCREEN_PX = 800  # [px] square window
ROAD = (205, 205, 205)
BLOCK = (120, 160, 110)
BORDER = (0, 0, 0)
LANE = (250, 250, 250)
VEHICLE = (215, 40, 40)  # red, as in the paper's Figure 1
WALKER = (245, 150, 30)  # orange
EGO = (40, 90, 220)
RAY_FREE = (60, 170, 60)
RAY_HIT = (230, 200, 0)


class Renderer:
    """Draws one environment of a BatchWorld to a window or an RGB array."""

    def __init__(self, geometry: WorldGeometry, cfg: ScenarioConfig, *, human: bool) -> None:
        self.geometry, self.cfg, self.human = geometry, cfg, human
        pygame.display.init()
        pygame.font.init()
        if human:
            self.surface = pygame.display.set_mode((SCREEN_PX, SCREEN_PX))
            pygame.display.set_caption(f"echodrive - {cfg.name}")
        else:
            self.surface = pygame.Surface((SCREEN_PX, SCREEN_PX))
        self.scale = SCREEN_PX / (2 * cfg.map_half_size_m + 2.0)  # [px/m]
        self.font = pygame.font.Font(None, 26)
        self.clock = pygame.time.Clock()
        self._blocks = [self._px_poly(p) for p in block_polygons(cfg)]
        self._lanes = [self._px_poly(r) for r in lane_routes(cfg)]

    def _px(self, x: float, y: float) -> tuple[int, int]:
        return (int(SCREEN_PX / 2 + x * self.scale), int(SCREEN_PX / 2 - y * self.scale))

    def _px_poly(self, pts: np.ndarray) -> list[tuple[int, int]]:
        return [self._px(x, y) for x, y in pts]

    def _draw_static(self) -> None:
        s = self.surface
        s.fill(BLOCK)
        a = self.cfg.map_half_size_m
        corner = self._px(-a, a)
        pygame.draw.rect(s, ROAD, (*corner, int(2 * a * self.scale), int(2 * a * self.scale)))
        for poly in self._blocks:
            pygame.draw.polygon(s, BLOCK, poly)
        for lane in self._lanes:
            pygame.draw.lines(s, LANE, True, lane, 1)
        for x1, y1, x2, y2 in self.geometry.segments:
            pygame.draw.line(s, BORDER, self._px(x1, y1), self._px(x2, y2), 3)
        for cx, cy, r in self.geometry.circles:
            pygame.draw.circle(s, BLOCK, self._px(cx, cy), int(r * self.scale))
            pygame.draw.circle(s, BORDER, self._px(cx, cy), int(r * self.scale), 3)

    def draw(self, world, i: int, ranges: np.ndarray, collision: str | None) -> np.ndarray | None:
        """Draw env ``i`` and the kind of its collision, if any ("obstacle", "border").

        Returns an (H, W, 3) uint8 frame unless drawing to a window.
        """
        if self.human:
            pygame.event.pump()
        self._draw_static()
        s, cfg = self.surface, self.cfg
        vehicle_px = max(4, int(cfg.red_radius_m * self.scale))
        for x, y in world.vehicle_xy[i]:
            pygame.draw.circle(s, VEHICLE, self._px(x, y), vehicle_px)
        walker_px = max(4, int(cfg.orange_radius_m * self.scale))
        for x, y in world.walkers[i, :, :2]:
            pygame.draw.circle(s, WALKER, self._px(x, y), walker_px)
        x, y, h = world.ego[i]
        for a, r in zip(sensor_angles_rad(), ranges, strict=True):
            sx, sy = x + cfg.ego_radius_m * math.cos(h + a), y + cfg.ego_radius_m * math.sin(h + a)
            ex, ey = sx + float(r) * math.cos(h + a), sy + float(r) * math.sin(h + a)
            colour = RAY_FREE if r >= NO_ECHO_M else RAY_HIT
            pygame.draw.line(s, colour, self._px(sx, sy), self._px(ex, ey), 2)
        pygame.draw.circle(s, EGO, self._px(x, y), max(3, int(cfg.ego_radius_m * self.scale)))
        nose = (x + cfg.ego_radius_m * math.cos(h), y + cfg.ego_radius_m * math.sin(h))
        pygame.draw.line(s, (255, 255, 255), self._px(x, y), self._px(*nose), 2)
        text = f"step {int(world.steps[i])}  {float(world.dist[i]):.1f} m"
        if collision:
            text += f"  CRASH: {collision}"
        s.blit(self.font.render(text, True, (0, 0, 0) if not collision else (200, 0, 0)), (10, 8))
        if self.human:
            pygame.display.flip()
            self.clock.tick(10)
            return None
        return np.transpose(pygame.surfarray.array3d(s), (1, 0, 2)).copy()

    def save_png(self, target) -> None:
        """Write the last frame as PNG to a path or a binary file object."""
        pygame.image.save(self.surface, target, "png")

    def close(self) -> None:
        if self.human:
            pygame.display.quit()
