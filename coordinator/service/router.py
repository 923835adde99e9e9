"""The coordinator's Zenoh router: authentication, access control and limits.

- User/password authentication (``transport/auth/usrpwd``) with the run's secret: a
  session that does not know it is refused when it opens.  Zenoh reads the password
  dictionary once, when the session opens, so the file lives only that long, in a
  directory only this user can enter.
- Access control, default deny, for every remote session whatever its credentials:
  it may query the run's four worker keys (and receive their replies) and declare a
  liveliness token under the run's ``workers/`` prefix.  It cannot declare queryables
  or subscribers, put, delete, or query or watch liveliness: another client can
  neither answer in the coordinator's name nor run a coordinator of its own on the
  run's workers.  Zenoh's rules cannot say "only its own token", "only with the
  lease": the service enforces those (``workers.py``, ``scheduler.py``).
- Limits: at most ``max_workers`` sessions (plus a few), and no message larger than
  the largest results payload allows.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import zenoh

from protocol import keys
from protocol.credentials import WORKER_USER
from protocol.messages import MAX_RESULTS_BYTES
from protocol.transport import SessionOptions, build_config, router_settings

SESSION_HEADROOM = 16  # sessions beyond max_workers: reconnecting workers whose old session lingers
MAX_ZENOH_MESSAGE_BYTES = MAX_RESULTS_BYTES + 1024 * 1024


def worker_access_control(namespace: str) -> dict:
    """Zenoh access control: remote sessions may only act as workers of this run."""
    worker_keys = [keys.info_key(namespace), keys.hello_key(namespace), keys.work_key(namespace)]
    worker_keys.append(keys.params_key(namespace))
    rules = [
        {"id": "worker-queries", "permission": "allow", "flows": ["ingress"], "messages": ["query"]},
        {"id": "coordinator-replies", "permission": "allow", "flows": ["egress"], "messages": ["reply"]},
    ]
    for rule in rules:
        rule["key_exprs"] = worker_keys
    rules.append(
        {
            "id": "worker-tokens",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["liveliness_token"],
            "key_exprs": [keys.workers_pattern(namespace)],
        }
    )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": "every-remote-session"}],
        "policies": [{"rules": [rule["id"] for rule in rules], "subjects": ["every-remote-session"]}],
    }


def router_config(
    listen: Sequence[str], options: SessionOptions, namespace: str, dictionary: Path, max_workers: int
) -> zenoh.Config:
    """The router's whole configuration (``TransportError`` if it cannot work); reads no file but
    the user's Zenoh file, so the command line can check it before anything starts."""
    settings = router_settings(
        listen, options, str(dictionary) if options.secret else None, max_workers + SESSION_HEADROOM
    )
    settings += [
        ("transport/link/rx/max_message_size", MAX_ZENOH_MESSAGE_BYTES),
        ("access_control", worker_access_control(namespace)),
    ]
    return build_config(settings, options.zenoh_config)


def open_router(
    listen: Sequence[str], options: SessionOptions, namespace: str, runtime_dir: Path, max_workers: int
) -> zenoh.Session:
    """Open the router session (raises ``zenoh.ZError`` or ``TransportError``)."""
    dictionary = runtime_dir / "users.txt"
    config = router_config(listen, options, namespace, dictionary, max_workers)
    if options.secret is not None:
        descriptor = os.open(dictionary, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(descriptor, "w") as file:
            file.write(f"{WORKER_USER}:{options.secret}\n")
    try:
        return zenoh.open(config)
    finally:
        dictionary.unlink(missing_ok=True)
