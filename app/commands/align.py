"""``slamlab align``: direct image alignment of one RGB-D pair (the exercise 3.2 / 4.2 (b) check)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any, Optional

import numpy as np
import typer

from app.config_schema import choice_enum, field_choices
from app.core.errors import ConfigError
from app.rgbd.frontend.alignment import DirectAlignmentConfig
from app.rgbd.tum import CAMERAS

Robust = choice_enum("Robust", field_choices(DirectAlignmentConfig, "robust"))
CAMERA_HELP = f"TUM camera ({' | '.join(CAMERAS)}; no undistortion) or 'fx,fy,cx,cy' in px."


def align_files(
    ref_rgb: Path, ref_depth: Path, target_rgb: Path, target_depth: Path, camera: str,
    depth_scale: float = 5000.0, config: Any = None,
):
    """Read the two frames (grey in [0, 1], depth / depth_scale in metres), build the pyramids, align.

    ``camera``: fr1 | fr2 | fr3 (TUM calibrations, no undistortion) or 'fx,fy,cx,cy'. Returns the
    :class:`~app.rgbd.frontend.alignment.AlignmentResult`.
    """
    from app.rgbd.tum import camera_from_name, read_color, read_depth_raw, rgb_to_gray
    from app.rgbd.frontend.alignment import align
    from app.rgbd.frontend.pyramid import build_pyramid

    if depth_scale <= 0:
        raise ConfigError(f"--depth-scale must be positive, got {depth_scale}")
    cfg = config or DirectAlignmentConfig()
    K = camera_from_name(camera).K
    pyrs = []
    for rgb, depth in ((ref_rgb, ref_depth), (target_rgb, target_depth)):
        gray = rgb_to_gray(read_color(rgb))
        depth_m = read_depth_raw(depth).astype(np.float32) / np.float32(depth_scale)
        if depth_m.shape != gray.shape:
            raise ConfigError(f"{depth}: depth size {depth_m.shape[::-1]} differs from {rgb} {gray.shape[::-1]}")
        pyrs.append(build_pyramid(gray, depth_m, K, cfg.levels))
    return align(pyrs[0], pyrs[1], cfg)


def save_pyramid_figure(rgb: Path, depth: Path, camera: str, out: Path, depth_scale: float = 5000.0,
                        levels: int = 5) -> list[tuple[int, int]]:
    """Exercise 4.2 (a): grey image and depth at the original resolution and every downsampled level,
    side by side at their true pixel sizes (one PNG). Returns the (width, height) of each level."""
    from app.core.figures import new_figure
    from app.rgbd.tum import camera_from_name, read_color, read_depth_raw, rgb_to_gray
    from app.rgbd.frontend.pyramid import build_pyramid

    gray = rgb_to_gray(read_color(rgb))
    depth_m = read_depth_raw(depth).astype(np.float32) / np.float32(depth_scale)
    pyr = build_pyramid(gray, depth_m, camera_from_name(camera).K, levels)
    fig = new_figure(figsize=(3.0 * levels, 5.0), layout="constrained")
    axs = fig.subplots(2, levels, squeeze=False)
    vmax = float(np.percentile(depth_m[depth_m > 0], 99)) if (depth_m > 0).any() else 1.0
    for lvl in pyr:
        h, w = lvl.shape
        K = lvl.K
        axs[0, lvl.level].imshow(lvl.gray, cmap="gray", vmin=0, vmax=1, interpolation="nearest")
        axs[0, lvl.level].set_title(f"level {lvl.level}: {w}x{h}\nfx={K[0, 0]:.1f} cx={K[0, 2]:.2f}", fontsize=9)
        d = np.where(lvl.depth > 0, lvl.depth, np.nan)
        im = axs[1, lvl.level].imshow(d, cmap="viridis", vmin=0, vmax=vmax, interpolation="nearest")
        axs[1, lvl.level].set_title(f"depth ({100 * (lvl.depth > 0).mean():.0f}% valid)", fontsize=9)
        for ax in axs[:, lvl.level]:
            ax.set_xticks([])
            ax.set_yticks([])
    fig.colorbar(im, ax=axs[1, :].tolist(), shrink=0.8, label="depth [m] (white: invalid)")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    return [(lv.shape[1], lv.shape[0]) for lv in pyr]


def register(app: typer.Typer) -> None:
    @app.command()
    def pyramid(
        rgb: Annotated[Path, typer.Option("--rgb", help="Colour image.")],
        depth: Annotated[Path, typer.Option("--depth", help="16-bit depth PNG.")],
        out: Annotated[Path, typer.Option("--out", help="PNG to write.")],
        force: Annotated[bool, typer.Option("--force", help="Replace an existing --out (moved aside, never "
                                            "overwritten).")] = False,
        camera: Annotated[str, typer.Option("--camera", help=CAMERA_HELP)] = "fr1",
        depth_scale: Annotated[float, typer.Option("--depth-scale", help="Depth units per metre.")] = 5000.0,
        levels: Annotated[int, typer.Option("--levels", min=1, max=8)] = 5,
    ) -> None:
        """Show an RGB-D frame at full resolution and every downsampled pyramid level (one PNG)."""
        from app.core.output_guard import check_output_file, prepare_output_file

        check_output_file(out, force)
        sizes = save_pyramid_figure(rgb, depth, camera, prepare_output_file(out, force), depth_scale, levels)
        typer.echo("levels: " + ", ".join(f"{w}x{h}" for w, h in sizes) + f"; wrote {out}")

    @app.command()
    def align(
        ref_rgb: Annotated[Path, typer.Option("--ref-rgb", help="Reference colour image.")],
        ref_depth: Annotated[Path, typer.Option("--ref-depth", help="Reference 16-bit depth PNG.")],
        target_rgb: Annotated[Path, typer.Option("--target-rgb", help="Target colour image.")],
        target_depth: Annotated[Path, typer.Option("--target-depth", help="Target 16-bit depth PNG.")],
        camera: Annotated[str, typer.Option("--camera", help=CAMERA_HELP)] = "fr1",
        depth_scale: Annotated[float, typer.Option("--depth-scale", help="Depth units per metre.")] = 5000.0,
        finest_level: Annotated[int, typer.Option("--finest-level", help="0 = full resolution, 1 = half, ...")] = 1,
        robust: Annotated[Robust, typer.Option("--robust", help="Robust weights of the residuals.")] = Robust(
            DirectAlignmentConfig.model_fields["robust"].default),
        depth_term: Annotated[bool, typer.Option("--depth-term/--no-depth-term")] = False,
        out: Annotated[Optional[Path], typer.Option("--out", help="Write the result as JSON here.")] = None,
        force: Annotated[bool, typer.Option("--force", help="Replace an existing --out (moved aside, never "
                                            "overwritten).")] = False,
    ) -> None:
        """Align a reference RGB-D frame to a target frame; prints xi = (v, w) with T = exp(xi^) mapping
        reference-camera points into the target camera."""
        from pydantic import ValidationError

        from app.core.output_guard import check_output_file, prepare_output_file

        if out is not None:
            check_output_file(out, force)  # before the work: a refused --out costs nothing
        try:
            cfg = DirectAlignmentConfig(finest_level=finest_level, robust=robust.value, depth_term=depth_term)
        except ValidationError as exc:
            raise ConfigError(f"align options: {exc.errors()[0]['msg']}") from None
        from app.rgbd.frontend.alignment import warm_up

        # the numba kernels load (or compile, the first time on a machine) before the timed alignment
        jit_s = warm_up()
        res = align_files(ref_rgb, ref_depth, target_rgb, target_depth, camera, depth_scale, cfg)
        xi = ", ".join(f"{x:+.6f}" for x in res.xi)
        typer.echo(f"xi = [v; w] = [{xi}]")
        typer.echo(f"success: {res.success} ({res.reason}); iterations per level: "
                   f"{dict(sorted(res.iterations.items(), reverse=True))}; valid pixels: "
                   f"{100 * res.valid_fraction:.1f}%; {1e3 * res.time_s:.1f} ms (kernels loaded or compiled "
                   f"before it in {jit_s:.1f} s, not counted)")
        if out is not None:
            prepare_output_file(out, force).write_text(json.dumps(res.to_dict(), indent=2) + "\n")
            typer.echo(f"wrote {out}")
