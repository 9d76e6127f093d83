"""``slamlab noise-estimate CONFIG``: the pixel noise (and the velocity noise) of a vislam config's drive from the
batch optimum's residuals, without ground truth (:mod:`app.vislam.noise_estimation`): the white-noise Helmert
estimate, its robust check, the lag-1 autocorrelation along tracks and the effective sigma for AR(1) track
errors. The config goes through the experiment loader (``--set`` overrides, every key validated); the result
is printed, and with ``--json FILE`` written as JSON (the summary and every solve)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer


def register(app: typer.Typer) -> None:
    @app.command("noise-estimate")
    def noise_estimate(
        config: Annotated[Path, typer.Argument(help="A vislam experiment YAML (stereo dataset: ece276a or vi_sim).")],
        data_root: Annotated[Optional[Path], typer.Option("--data-root", help="Dataset root (default: "
                                                          "$SLAMLAB_DATA or ./data).")] = None,
        set_: Annotated[Optional[list[str]], typer.Option("--set", help="Override a config key (repeatable).")] = None,
        gate_probability: Annotated[Optional[float], typer.Option(
            "--gate-probability", help="Accepted observations: whitened squared norm <= chi2_3 at this "
            "probability (default: the module's GATE_PROBABILITY).")] = None,
        max_solves: Annotated[Optional[int], typer.Option("--max-solves", help="Batch solves at most.")] = None,
        joint: Annotated[bool, typer.Option("--joint", help="Update the motion sigmas with the pixel sigma after "
                                            "every solve (default: the pixel sigma alone).")] = False,
        sigma_px_start: Annotated[Optional[float], typer.Option(
            "--sigma-px-start", help="Start the iteration here instead of at the config's noise.sigma_px.")] = None,
        json_out: Annotated[Optional[Path], typer.Option("--json", help="Also write the estimate (summary and "
                                                         "every solve) to this JSON file (an existing one is "
                                                         "moved aside, never overwritten).")] = None,
    ) -> None:
        """Estimate noise.sigma_px of a vislam drive from its own residuals (no ground truth) and the
        effective sigma for correlated track errors."""
        from app.core.errors import ConfigError
        from app.core.paths import resolve_data_root
        from app.experiment import load_config
        from app.vislam.config import VislamExperimentConfig
        from app.vislam.noise_estimation import (GATE_PROBABILITY, OUTER_MAX_SOLVES, estimate_noise,
                                                 format_estimate, load_measurements)

        cfg = load_config(config, set_ or [])
        if not isinstance(cfg, VislamExperimentConfig):
            raise ConfigError(f"{config}: key 'family': noise estimation needs a vislam config, got "
                              f"{getattr(cfg, 'family', None)!r}")
        p = GATE_PROBABILITY if gate_probability is None else gate_probability
        if not 0.0 < p < 1.0:
            raise ConfigError(f"--gate-probability must be in (0, 1), got {p}")
        if max_solves is not None and max_solves < 1:
            raise ConfigError(f"--max-solves must be at least 1, got {max_solves}")
        if sigma_px_start is not None and not sigma_px_start > 0.0:
            raise ConfigError(f"--sigma-px-start must be positive, got {sigma_px_start}")
        if json_out is not None:  # a --json that can never be written is refused before the solves
            from app.core.output_guard import check_output_file

            check_output_file(json_out, force=True, option="--json")
        seq = load_measurements(cfg, resolve_data_root(data_root))
        est = estimate_noise(cfg, seq, p, OUTER_MAX_SOLVES if max_solves is None else max_solves, joint,
                             sigma_px_start,
                             log=lambda h: typer.echo(" ".join(f"{k}={v:.6g}" for k, v in h.items())))
        for line in format_estimate(est):
            typer.echo(line)
        if json_out is not None:
            from app.core.output_guard import prepare_output_file

            doc = {"config": str(config), **est.summary()}
            prepare_output_file(json_out, force=True).write_text(json.dumps(doc, indent=2))
            typer.echo(f"written: {json_out}")
