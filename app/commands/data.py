"""``slamlab data fetch tum <sequence>``: download a TUM RGB-D sequence into the data root."""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer


def register(app: typer.Typer) -> None:
    data_app = typer.Typer(no_args_is_help=False, help="Dataset management (download).")
    fetch_app = typer.Typer(no_args_is_help=False, help="Download a dataset.")
    data_app.add_typer(fetch_app, name="fetch")
    app.add_typer(data_app, name="data")

    @fetch_app.command("tum")
    def fetch_tum_cmd(
        sequence: Annotated[str, typer.Argument(help="e.g. freiburg2_desk, fr1/xyz.")],
        dest: Annotated[Optional[Path], typer.Option("--dest", help="Default: <data root>/tum_rgbd.")] = None,
        base_url: Annotated[Optional[str], typer.Option("--base-url", help="Mirror of .../rgbd/dataset.")] = None,
        sha256: Annotated[Optional[str], typer.Option("--sha256", help="Expected SHA-256 of the .tgz.")] = None,
        keep_archive: Annotated[bool, typer.Option("--keep-archive")] = False,
        data_root: Annotated[Optional[Path], typer.Option("--data-root")] = None,
    ) -> None:
        """Download (resumable) and unpack rgbd_dataset_<sequence>.tgz; never leaves a half-unpacked folder."""
        from app.core.errors import RunFolderError
        from app.core.output_guard import check_output_location
        from app.core.paths import resolve_data_root
        from app.rgbd.fetch import DEFAULT_BASE_URL, fetch_tum
        from app.core.progress import progress

        target = dest if dest is not None else resolve_data_root(data_root) / "tum_rgbd"
        # a destination that can never hold the sequence is refused before the download
        if target.exists() and not target.is_dir():
            raise RunFolderError(f"{target}: exists and is not a folder (--dest is the folder the sequence "
                                 f"is unpacked into)")
        check_output_location(target)
        state = {"last": 0}
        with progress(1000, f"fetch {sequence}") as advance:
            def on_bytes(done: int, total: int | None) -> None:
                if total:
                    permille = int(1000 * done / total)
                    for _ in range(permille - state["last"]):
                        advance()
                    state["last"] = permille

            out = fetch_tum(sequence, target, base_url or DEFAULT_BASE_URL, sha256, keep_archive, on_bytes,
                            log=typer.echo)
        typer.echo(str(out))
