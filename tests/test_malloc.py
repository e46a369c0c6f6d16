"""ragno.runtime.malloc: freed memory kept for reuse, seen as page faults saved (in a fresh process each)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

PROBE = r"""
import json, resource, sys
import torch
from ragno.runtime.malloc import tune_malloc
tuned = tune_malloc()
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
sizes = [k << 18 for k in range(1, 25)]  # 1 to 24 MiB, four alive at a time, as a forward's maps come and go
def forward():
    alive = []
    for n in sizes:
        alive.append(torch.ones(n))
        if len(alive) > 3:
            alive.pop(0)
forward()  # warm-up: the first maps page-fault either way
before = faults()
for _ in range(10):
    forward()
print(json.dumps({"tuned": tuned, "faults": faults() - before}))
"""


def probe(env_value: str | None) -> dict:
    env = dict(os.environ)
    env.pop("RAGNO_MALLOC", None)
    if env_value is not None:
        env["RAGNO_MALLOC"] = env_value
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_tuned_allocator_reuses_memory() -> None:
    tuned, default = probe(None), probe("default")
    assert tuned["tuned"] is True and default["tuned"] is False
    # 10 rounds of 300 MiB made and dropped are 768,000 pages: glibc's default faults on most of them,
    # the tuned heap on few (what fragmentation adds).
    assert default["faults"] > 100_000, default
    # Measured here: tuned 5,376-12,032 (how the heap fragments varies), default 187,000-346,000.
    assert tuned["faults"] < default["faults"] / 8, (tuned, default)


def test_cli_tunes_before_any_command(monkeypatch: pytest.MonkeyPatch) -> None:
    import ragno.runtime.malloc
    from ragno import cli

    calls: list[bool] = []
    monkeypatch.setattr(ragno.runtime.malloc, "tune_malloc", lambda: calls.append(True) or True)
    assert cli.main(["--help"]) == 0
    assert calls == [True]
