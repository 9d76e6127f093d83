"""``slamlab pgo``: optimise a pose-graph file (g2o / GTSAM text) with one of three solvers."""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from app.config_schema import choice_enum, field_choices
from app.rgbd.backend.optimise import SOLVERS, PGOConfig

Solver = choice_enum("Solver", SOLVERS)
RobustKernel = choice_enum("RobustKernel", field_choices(PGOConfig, "robust_kernel"))
RobustOn = choice_enum("RobustOn", field_choices(PGOConfig, "robust_on"))
# the command-line option that sets each PGOConfig key (named in a validation error)
OPTION_OF = {"solver": "--solver", "max_iterations": "--max-iterations", "robust_kernel": "--robust",
             "robust_threshold": "--robust-threshold", "robust_on": "--robust-on"}


def register(app: typer.Typer) -> None:
    @app.command()
    def pgo(
        graph_file: Annotated[str, typer.Argument(
            help="Pose graph (g2o VERTEX_SE3:QUAT/EDGE_SE3:QUAT or GTSAM EDGE3), or gtsam:NAME "
                 "for a file shipped with gtsam (e.g. gtsam:sphere2500.txt).")],
        solver: Annotated[Solver, typer.Option("--solver", help="Pose-graph solver.")] = Solver(
            PGOConfig.model_fields["solver"].default),
        out: Annotated[Optional[Path], typer.Option("--out", help="Output folder (default: results/<time>_pgo).")] = None,
        max_iterations: Annotated[Optional[int], typer.Option("--max-iterations")] = None,
        robust: Annotated[RobustKernel, typer.Option("--robust", help="Robust kernel on the edges.")] = RobustKernel(
            PGOConfig.model_fields["robust_kernel"].default),
        robust_threshold: Annotated[float, typer.Option("--robust-threshold", help="Kernel width, Mahalanobis units.")] = 1.345,
        robust_on: Annotated[RobustOn, typer.Option("--robust-on", help="Edges the kernel applies to: loops "
                                                    "(edges with |j - i| > 1) or all.")] = RobustOn("all"),
        force: Annotated[bool, typer.Option("--force", help="Reuse a non-empty --out (old one moved aside).")] = False,
    ) -> None:
        """Optimise GRAPH_FILE; write optimised.g2o, metrics.json (initial/final error = GTSAM's
        graph.error of the between factors, iterations, runtime_s, solver) and iterations.json. A solver
        that fails on the graph (numerically singular) or diverges (non-finite or negative error) writes
        nothing: one line, exit code 3."""
        from pydantic import ValidationError

        from app.rgbd.backend.graph import read_graph, resolve_graph_path
        from app.core.errors import ConfigError
        from app.core.output_guard import check_output_folder, check_output_location
        from app.core.run_folder import DEFAULT_RESULTS_DIR

        try:
            cfg = PGOConfig(solver=solver.value, robust_kernel=robust.value, robust_threshold=robust_threshold,
                            robust_on=robust_on.value)
            if max_iterations is not None:
                cfg.gauss_newton.max_iterations = max_iterations
                cfg.gtsam_lm.max_iterations = max_iterations
        except ValidationError as exc:
            raise ConfigError("pgo: " + "; ".join(
                f"{OPTION_OF.get(str(err['loc'][-1]), '.'.join(map(str, err['loc'])))}: {err['msg']}"
                for err in exc.errors())) from None
        # before reading and optimising a possibly large graph
        if out is not None:
            check_output_folder(out, force)
        else:
            check_output_location(DEFAULT_RESULTS_DIR / "pgo", in_place=False)
        path = resolve_graph_path(graph_file)
        graph = read_graph(path)
        out_dir, res = solve_to_folder(graph, path, cfg, out, force)
        typer.echo(f"{solver.value}: error {res.initial_error:.6g} -> {res.final_error:.6g} in "
                   f"{res.iterations} iterations, {res.runtime_s:.2f} s; wrote {out_dir}")


def solve_to_folder(graph, path: Path, cfg: PGOConfig, out: Path | None, force: bool):
    """Optimise ``graph`` (read from ``path``) with ``cfg`` and write ``optimised.g2o``, ``metrics.json`` and
    ``iterations.json`` into ``out`` (None: ``results/<time>_pgo``); (the folder, the result). A solver that
    fails raises before the folder is made."""
    from app.core.run_folder import prepare_output_dir, write_json
    from app.rgbd.backend.graph import write_g2o
    from app.rgbd.backend.optimise import optimise_pose_graph

    res = optimise_pose_graph(graph, cfg)
    out_dir = prepare_output_dir(out, "pgo", force=force)
    opt = graph.copy()
    opt.poses = res.poses
    write_g2o(opt, out_dir / "optimised.g2o")
    metrics = res.metrics() | {"graph_file": str(path), "poses": len(graph.poses),
                               "edges": len(graph.edges), "robust_kernel": cfg.robust_kernel}
    write_json(out_dir / "metrics.json", metrics)  # NaN / inf as null
    write_json(out_dir / "iterations.json", res.log, indent=1)
    return out_dir, res
