"""The car's live page: watch what it senses and decides, stop it, drive it by hand.

``echodrive run --web [HOST:]PORT`` serves it (docs/raspberry-pi.md, section
10): :mod:`.controls` decides what the page may change in the next command,
:mod:`.protocol` checks its messages, :mod:`.live` is the loop's side,
:mod:`.server` the websocket server, ``static/`` the page itself.
"""

from __future__ import annotations

import os
import secrets

#: Environment variable that sets the page's token (before the car config's).
TOKEN_ENV = "ECHODRIVE_WEB_TOKEN"


def page_token(configured: str | None = None) -> str:
    """The token every control message must carry: from the environment, else the car
    config's ``[web] token``, else a fresh one."""
    from echodrive.deploy.carconfig import WEB_TOKEN_MIN_CHARS
    from echodrive.errors import ConfigError

    token = os.environ.get(TOKEN_ENV)
    if token is None:
        return configured or secrets.token_urlsafe(18)
    if len(token) < WEB_TOKEN_MIN_CHARS or not token.isascii() or not token.isprintable():
        raise ConfigError(f"{TOKEN_ENV}: at least {WEB_TOKEN_MIN_CHARS} printable ASCII characters")
    return token


def open_dashboard(address: str, car, policy, model: str, max_duty_permille: int):
    """Start the page's server for a run; (its LiveState, for the loop, and the server).

    Raises:
        ConfigError: a bad address, one that cannot be bound, or a bad token.
        EchodriveError: the ``web`` extra (websockets) is missing.
    """
    from echodrive.deploy.dashboard.controls import Controls
    from echodrive.deploy.dashboard.live import LiveState
    from echodrive.deploy.dashboard.server import DashboardServer, parse_web_address

    host, port = parse_web_address(address)
    controls = Controls(
        max_duty_permille, lambda left, right: (car.left.apply(left), car.right.apply(right))
    )
    algorithm = getattr(policy, "metadata", {}).get("algorithm", str(policy.kind))
    about = {"model": os.path.basename(model), "algorithm": algorithm, "car": car.name}
    live = LiveState(controls, policy, about, car.sensor_angles_deg)
    server = DashboardServer(live, host, port, page_token(car.web_token))
    server.start()
    return live, server
