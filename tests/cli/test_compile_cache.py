"""The command line turns JAX's persistent compilation cache on, and off on request."""

from __future__ import annotations

from pathlib import Path

import jax
import pytest

from epcjax.cli import compile_cache_dir, main

KEYS = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
        "jax_persistent_cache_min_entry_size_bytes")  # fmt: skip


@pytest.fixture
def jax_cache_config(monkeypatch):
    """Restore JAX's cache settings afterwards; no EPCJAX_* cache variables from the caller."""
    saved = {k: getattr(jax.config, k) for k in KEYS}
    for var in ("EPCJAX_COMPILE_CACHE", "EPCJAX_CACHE_DIR", "XDG_CACHE_HOME"):
        monkeypatch.delenv(var, raising=False)
    yield
    for k, v in saved.items():
        jax.config.update(k, v)


def _main_fails_fast(tmp_path, *flags):
    """Run a command that passes the parser, then stops on bad input before compiling anything."""
    with pytest.raises(SystemExit):
        main(["sweep", "--out", str(tmp_path / "out"), *flags])


def test_on_by_default_in_the_folder_of_epcjax_cache_dir(tmp_path, monkeypatch, jax_cache_config):
    monkeypatch.setenv("EPCJAX_CACHE_DIR", str(tmp_path / "cache"))
    jax.config.update("jax_compilation_cache_dir", None)
    _main_fails_fast(tmp_path)
    assert jax.config.jax_compilation_cache_dir == str(tmp_path / "cache")
    assert (tmp_path / "cache").is_dir()
    assert jax.config.jax_persistent_cache_min_compile_time_secs < 1.0  # JAX's default would skip small programs
    assert jax.config.jax_persistent_cache_min_entry_size_bytes == -1


def test_default_folder_follows_xdg_cache_home(tmp_path, monkeypatch, jax_cache_config):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compile_cache_dir() == tmp_path / "xdg" / "epcjax" / "jax"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert compile_cache_dir() == Path(tmp_path / "home" / ".cache" / "epcjax" / "jax")


def test_the_flag_turns_it_off(tmp_path, monkeypatch, jax_cache_config):
    monkeypatch.setenv("EPCJAX_CACHE_DIR", str(tmp_path / "cache"))
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "elsewhere"))
    _main_fails_fast(tmp_path, "--no-compile-cache")
    assert jax.config.jax_compilation_cache_dir is None
    assert not (tmp_path / "cache").exists()


@pytest.mark.parametrize("value", ["0", "false", "OFF"])
def test_the_environment_variable_turns_it_off(tmp_path, monkeypatch, jax_cache_config, value):
    monkeypatch.setenv("EPCJAX_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("EPCJAX_COMPILE_CACHE", value)
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "elsewhere"))
    _main_fails_fast(tmp_path)
    assert jax.config.jax_compilation_cache_dir is None
    monkeypatch.setenv("EPCJAX_COMPILE_CACHE", "1")
    _main_fails_fast(tmp_path)
    assert jax.config.jax_compilation_cache_dir == str(tmp_path / "cache")


SECOND_PROCESS = r"""
import json, sys
from collections import Counter
import jax
events = Counter()
jax.monitoring.register_event_listener(lambda e, **kw: events.update({e: 1}))
import epcjax  # turns the cache on (EPCJAX_CACHE_DIR)
tr = epcjax.simulate(epcjax.make_model("m2"), "clutching", n_save=101)
print("RESULT " + json.dumps({"dir": jax.config.jax_compilation_cache_dir, "x": float(tr.y[-1, 2]),
      "requests": events["/jax/compilation_cache/compile_requests_use_cache"],
      "hits": events["/jax/compilation_cache/cache_hits"]}))
"""


def test_import_turns_the_cache_on_and_a_second_process_compiles_nothing(tmp_path):
    """``import epcjax`` alone turns the persistent cache on: a first process compiles and stores
    every program of a solve, a second one with the same programs loads all of them (JAX's own
    monitoring events: every compile request a cache hit) and gets the same result; with
    EPCJAX_COMPILE_CACHE=0 the import leaves the cache off."""
    import json
    import os
    import subprocess
    import sys

    def run(**env):
        out = subprocess.run([sys.executable, "-c", SECOND_PROCESS], capture_output=True, text=True, timeout=300,
                             env={**os.environ, "EPCJAX_CACHE_DIR": str(tmp_path / "cache"), **env})  # fmt: skip
        line = next((ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")), None)
        assert line, out.stderr[-2000:]
        return json.loads(line[7:])

    first = run(EPCJAX_COMPILE_CACHE="1")
    assert first["dir"] == str(tmp_path / "cache") and first["requests"] >= 1 and first["hits"] == 0
    assert any((tmp_path / "cache").iterdir())
    second = run(EPCJAX_COMPILE_CACHE="1")
    assert second["requests"] == first["requests"] and second["hits"] == second["requests"]
    assert second["x"] == first["x"]
    off = run(EPCJAX_COMPILE_CACHE="0")
    assert off["dir"] is None and off["hits"] == 0 and off["x"] == first["x"]
