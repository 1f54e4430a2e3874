"""The ``epcjax`` subcommands of the training layer: ``train``, ``evaluate``, ``benchmark-policies``.

One module per command, each with ``register(subparsers)`` like the modules of `epcjax.cli`;
`epcjax.cli` finds them through the ``epcjax.commands`` entry points of pyproject.toml (the
package itself never imports ``training``). Nothing heavy is imported at registration.
"""

RL_EXTRA_HINT = 'install the rl extra: pip install -e ".[rl]"'


def require_rl(what: str) -> None:
    """Raise `epcjax.cli.UsageError` naming the missing modules unless rejax and gymnax import."""
    import importlib.util

    from epcjax.cli import UsageError

    missing = [m for m in ("rejax", "gymnax") if importlib.util.find_spec(m) is None]
    if missing:
        raise UsageError(f"{what} needs {' and '.join(missing)}, which {'is' if len(missing) == 1 else 'are'} not "
                         f"installed; {RL_EXTRA_HINT}")  # fmt: skip
