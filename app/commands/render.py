"""``slamlab render``: a synthetic TUM RGB-D sequence along a TUM-format trajectory."""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from app.config_schema import choice_enum
from app.core.errors import ConfigError
from app.rgbd.tum import CAMERAS

# app.rgbd.render (RenderConfig) is imported by the command itself: it loads open3d (0.7 s)
Camera = choice_enum("Camera", list(CAMERAS))


def load_render_config(config: Path | None, overrides: dict) -> "RenderConfig":  # noqa: F821
    """RenderConfig from an optional YAML file, then CLI values (only those given) on top."""
    from pydantic import ValidationError

    from app.experiment import format_validation_error, read_yaml
    from app.rgbd.render import RenderConfig

    raw = read_yaml(config) if config is not None else {}
    if not isinstance(raw, dict):
        raise ConfigError(f"{config}: top level must be a mapping")
    raw.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return RenderConfig.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, str(config or "render options"), RenderConfig)) from None


def register(app: typer.Typer) -> None:
    @app.command()
    def render(
        trajectory: Annotated[Path, typer.Option("--trajectory", help="TUM trajectory (camera-to-world).")],
        out: Annotated[Path, typer.Option("--out", help="Output sequence folder.")],
        camera: Annotated[Optional[Camera], typer.Option(
            "--camera", help="Intrinsics of this TUM Kinect (default: the render config's).")] = None,
        fps: Annotated[Optional[float], typer.Option("--fps")] = None,
        start: Annotated[Optional[float], typer.Option("--start", help="Offset from the first pose (s).")] = None,
        duration: Annotated[Optional[float], typer.Option("--duration", help="Length in s (default: all).")] = None,
        seed: Annotated[Optional[int], typer.Option("--seed")] = None,
        width: Annotated[Optional[int], typer.Option("--width")] = None,
        height: Annotated[Optional[int], typer.Option("--height")] = None,
        config: Annotated[Optional[Path], typer.Option("--config", help="RenderConfig YAML (scene, sensor).")] = None,
        force: Annotated[bool, typer.Option("--force", help="Replace a non-empty --out: the old folder is moved "
                                            "aside, never overwritten or deleted.")] = False,
    ) -> None:
        """Render rgb/, depth/, rgb.txt, depth.txt, groundtruth.txt (+ render.json) of a textured room.
        Never writes into a folder holding a dataset (its own earlier renders excepted)."""
        from app.core.output_guard import check_output_folder, move_aside
        from app.core.progress import progress
        from app.rgbd.render import frame_stamps, render_sequence
        from app.rgbd.tum import read_tum_trajectory

        cfg = load_render_config(config, dict(camera=None if camera is None else camera.value, fps=fps,
                                              start_s=start, duration_s=duration,
                                              seed=seed, width=width, height=height))
        check_output_folder(out, force)
        traj = read_tum_trajectory(trajectory)
        n = len(frame_stamps(traj, cfg))
        source = trajectory
        if out.is_dir() and any(out.iterdir()):
            aside = move_aside(out)
            typer.echo(f"moved the old {out} aside to {aside}", err=True)
            if trajectory.absolute().is_relative_to(out.absolute()):  # the trajectory went with it
                source = aside / trajectory.absolute().relative_to(out.absolute())
        out.mkdir(parents=True, exist_ok=True)
        with progress(n, "render") as advance:
            info = render_sequence(traj, out, cfg, on_step=advance, source=str(source))
        t = info["timing"]
        typer.echo(f"{out}: {info['frames']} frames {cfg.width}x{cfg.height} in {t['total_s']:.1f} s "
                   f"({1e3 * t['frame_median_s']:.0f} ms/frame median)")
