"""pygame drawing of the urban world, and the interactive window of ``echodrive sim``.

:class:`Renderer` draws roads, blocks, lanes, obstacles, the car and its rays
to a window or an RGB array. :class:`Window` is the interactive viewer: keys
come from pygame's event queue (a short tap between two frames is still
seen), a help overlay lists them, and a policy or the arrow keys drive.

Kept apart from the physics (as highway-env keeps graphics.py apart from its
kinematics): importing this module is the only way echodrive imports pygame.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Callable, Sequence

import numpy as np

from echodrive.errors import ConfigError
from echodrive.layout import NO_ECHO_M, Action, sensor_angles_rad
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
OVERLAY = (0, 0, 0, 190)  # translucent black behind the help text
OVERLAY_TEXT = (255, 255, 255)


class Renderer:
    """Draws one environment of a BatchWorld to a window or an RGB array."""

    def __init__(
        self, geometry: WorldGeometry, cfg: ScenarioConfig, *, human: bool, fps: int = 10
    ) -> None:
        self.geometry, self.cfg, self.human = geometry, cfg, human
        self.fps = fps  # [frames/s] a window's frame-rate cap; 0 draws as fast as it can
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

    def draw(
        self,
        world,
        i: int,
        ranges: np.ndarray,
        collision: str | None,
        *,
        status: str = "",
        overlay: Sequence[str] = (),
    ) -> np.ndarray | None:
        """Draw env ``i`` and the kind of its collision, if any ("obstacle", "border").

        ``status`` is appended to the top line; ``overlay`` lines are drawn in
        a box over the world. Returns an (H, W, 3) uint8 frame unless drawing
        to a window.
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
        if status:
            text += f"  {status}"
        s.blit(self.font.render(text, True, (0, 0, 0) if not collision else (200, 0, 0)), (10, 8))
        if overlay:
            self._draw_overlay(overlay)
        if self.human:
            pygame.display.flip()
            self.clock.tick(self.fps)
            return None
        return np.transpose(pygame.surfarray.array3d(s), (1, 0, 2)).copy()

    def _draw_overlay(self, lines: Sequence[str]) -> None:
        line_px = self.font.get_linesize()
        box = pygame.Surface((SCREEN_PX - 80, line_px * len(lines) + 24), pygame.SRCALPHA)
        box.fill(OVERLAY)
        for n, line in enumerate(lines):
            y = 12 + n * line_px
            for column, part in zip((14, 170), line.split("\t"), strict=False):
                box.blit(self.font.render(part, True, OVERLAY_TEXT), (column, y))
        self.surface.blit(box, (40, 50))

    def save_png(self, target) -> None:
        """Write the last frame as PNG to a path or a binary file object."""
        pygame.image.save(self.surface, target, "png")

    def close(self) -> None:
        if self.human:
            pygame.display.quit()


END_HOLD_FRAMES = 15  # [frames] a finished episode stays on screen: 1.5 s at 10 frames/s
#: Help overlay lines; a tab separates the keys from what they do.
HELP_LINES = (
    "Keys",
    "h\tshow or hide this help",
    "q, Esc\tquit",
    "space\tpause / resume",
    "n\tone step while paused",
    "r\ta new episode, with the next seed",
    "UP, no key\tforward",
    "DOWN\tstop",
    "LEFT, RIGHT\tturn",
    "\twith --policy or --model, a held arrow overrides it",
    "",
    "A crash shows CRASH in red for 1.5 s, then a new episode starts",
    "with the next seed; so does an episode that reaches its step limit.",
)
#: Arrow keys and their actions, in priority order when several are down.
_ARROWS = {
    pygame.K_DOWN: Action.STOP,
    pygame.K_LEFT: Action.LEFT,
    pygame.K_RIGHT: Action.RIGHT,
    pygame.K_UP: Action.FORWARD,
}


def display_problem() -> str | None:
    """Why no window can be shown here (no display, or SDL fell back to none); None if one can."""
    asked = os.environ.get("SDL_VIDEODRIVER", "")
    needs_display = os.name == "posix" and sys.platform != "darwin"
    if (
        not asked
        and needs_display
        and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    ):
        return "no display to open a window on (DISPLAY and WAYLAND_DISPLAY are not set)"
    try:
        pygame.display.init()
    except pygame.error as exc:
        return f"cannot open a display ({exc})"
    driver = pygame.display.get_driver()
    if driver in ("offscreen", "dummy") and driver != asked:
        pygame.display.quit()
        tried = (
            f"DISPLAY={os.environ['DISPLAY']} cannot be opened; "
            if os.environ.get("DISPLAY")
            else ""
        )
        return f"no display to open a window on ({tried}SDL fell back to its {driver!r} driver)"
    return None


class Window:
    """The interactive viewer of one ``UrbanEnv``: a policy or the arrow keys drive.

    Keys are read from pygame's event queue by :meth:`frame`, so a key
    pressed and released between two frames still counts (an arrow tap
    steers for one step). ``HELP_LINES`` lists them. An episode that ends
    stays on screen for ``END_HOLD_FRAMES`` frames, then the next one starts
    with the next seed.
    """

    def __init__(
        self,
        env,
        *,
        seed: int,
        policy: Callable[[np.ndarray], np.ndarray] | None = None,
        driver: str = "you",
        fps: int = 10,
    ) -> None:
        self.env, self.policy, self.driver = env, policy, driver
        self.renderer = Renderer(env.world.geometry, env.scenario, human=True, fps=fps)
        self.show_help = False
        self.paused = False
        self.quit = False
        self._step_once = False
        self._restart = False
        self._held: set[int] = set()  # arrow keys down now
        self._tapped: set[int] = set()  # arrow keys pressed since the last step
        self.ended_frames: int | None = None  # frames shown since the episode ended
        self._new_episode(seed)

    def handle(self, event: pygame.event.Event) -> None:
        """Update the window's state from one pygame event."""
        if event.type == pygame.QUIT:
            self.quit = True
        elif event.type == pygame.WINDOWFOCUSLOST:
            self._held.clear()  # the key-up events go to another window
        elif event.type == pygame.KEYUP:
            self._held.discard(event.key)
        elif event.type == pygame.KEYDOWN:
            key = event.key
            if key in (pygame.K_q, pygame.K_ESCAPE):
                self.quit = True
            elif key == pygame.K_h:
                self.show_help = not self.show_help
            elif key == pygame.K_SPACE:
                self.paused = not self.paused
            elif key == pygame.K_n:
                self._step_once = True
            elif key == pygame.K_r:
                self._restart = True
            elif key in _ARROWS:
                self._held.add(key)
                self._tapped.add(key)

    def frame(self) -> bool:
        """Handle the queued events, advance unless paused, draw; False once asked to quit."""
        for event in pygame.event.get():
            self.handle(event)
        if self.quit:
            return False
        if self._restart:
            self._new_episode(self.seed + 1)
        elif not self.paused or self._step_once:
            self._advance()
        self._step_once = False
        self.renderer.draw(
            self.env.world,
            0,
            self.obs,
            self.collision,
            status=self.status(),
            overlay=HELP_LINES if self.show_help else (),
        )
        return True

    def run(self) -> None:
        """Show frames until ``q``, Esc or the window's close button; then close."""
        try:
            while self.frame():
                pass
        finally:
            self.close()

    def status(self) -> str:
        parts = [f"seed {self.seed}", f"{self.driver} driving"]
        manoeuvre = self.manoeuvre()
        if manoeuvre is not None:
            parts.append(f"RECOVERY: {manoeuvre}")
        if self.paused:
            parts.append("PAUSED")
        if self.ended_frames is not None and not self.collision:
            parts.append("step limit")
        return "  ".join([*parts, "h: help"])

    def manoeuvre(self) -> str | None:
        """The recovery manoeuvre the policy's driver is making (``spin``, ...), or None."""
        recovery = getattr(self.policy, "recovery", None)
        if recovery is None or not recovery.active[0]:
            return None
        return recovery.phase_name(0)

    def action(self) -> int:
        """The held (or tapped) arrow's action, else the policy's, else FORWARD."""
        keys = self._held | self._tapped
        for key, action in _ARROWS.items():
            if key in keys:
                return int(action)
        if self.policy is not None:
            return int(self.policy(self.obs[None])[0])
        return int(Action.FORWARD)

    def _advance(self) -> None:
        if self.ended_frames is None:
            self.obs, _r, term, trunc, info = self.env.step(self.action())
            self._tapped.clear()
            self.collision = info["collision"].kind
            if term or trunc:
                self.ended_frames = 0
            return
        self.ended_frames += 1
        if self.ended_frames >= END_HOLD_FRAMES:
            self._new_episode(self.seed + 1)

    def _new_episode(self, seed: int) -> None:
        self.seed = seed
        self.obs, _info = self.env.reset(seed=seed)
        reset = getattr(self.policy, "reset", None)
        if reset is not None:  # the recovery above a policy starts afresh
            reset(np.zeros(1, dtype=np.int64))
        self.collision: str | None = None
        self.ended_frames, self._restart = None, False
        self._tapped.clear()

    def close(self) -> None:
        self.renderer.close()
        self.env.close()
