"""CLI sub-commands; each module exposes ``register(app: typer.Typer) -> None`` (listed in app.cli.LAZY_COMMANDS)."""
