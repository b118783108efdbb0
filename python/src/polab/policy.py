"""A downloaded policy: the tar of ``config.json`` and ``actor.bpk`` that ``polab eval`` runs."""

from __future__ import annotations

import json
import os
import tarfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

CONFIG = "config.json"
ACTOR = "actor.bpk"


@dataclass(frozen=True)
class Policy:
    """A policy as :meth:`polab.Client.download_policy` saves it: ``config`` is the run's
    resolved training configuration (``config.json``) and ``actor_bytes`` the actor's weights
    as Burn recorded them (``actor.bpk``), raw.

    Python only reads it: running the actor needs polab's agent, in Rust, with ``polab eval
    --policy FILE`` (which takes the tar, its URL or the directory it unpacks to).
    """

    config: dict[str, Any]
    actor_bytes: bytes = field(repr=False)
    path: Path
    """The tar (or directory) it was read from."""


def load_policy(path: str | os.PathLike[str]) -> Policy:
    """Reads a policy tar (or a directory holding ``config.json`` and ``actor.bpk``, as the
    tar unpacks). Raises ``tarfile.ReadError`` when the file is no tar, ``ValueError`` when
    either member is missing or the configuration is not a JSON object."""
    path = Path(path)
    if path.is_dir():
        files = {
            name: (path / name).read_bytes() for name in (CONFIG, ACTOR) if (path / name).is_file()
        }
    else:
        files = {}
        with tarfile.open(path) as tar:
            for member in tar.getmembers():
                name = member.name.removeprefix("./")
                extracted = tar.extractfile(member) if name in (CONFIG, ACTOR) else None
                if extracted is not None:
                    files[name] = extracted.read()
    missing = [name for name in (CONFIG, ACTOR) if name not in files]
    if missing:
        raise ValueError(f"{path} is not a policy: it lacks {' and '.join(missing)}")
    config = json.loads(files[CONFIG])
    if not isinstance(config, dict):
        raise ValueError(f"{path}: {CONFIG} is not a JSON object")
    return Policy(config=config, actor_bytes=files[ACTOR], path=path)
