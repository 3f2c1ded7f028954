"""``posekit symmetries``: the geometric (shape-only) symmetries of each mesh of a models folder."""
from __future__ import annotations

import json
from pathlib import Path

import click

from ._common import (
    check_out_file,
    dataset_option,
    posekit_command,
    progress,
    quiet_option,
)


def _mesh_files(folder: Path) -> dict[int, Path]:
    from ..errors import DatasetError

    out = {}
    for ply in sorted(folder.glob("obj_*.ply")):
        try:
            out[int(ply.stem.split("_")[1])] = ply
        except (IndexError, ValueError):
            continue
    if not out:
        raise DatasetError(f"{folder}: no obj_NNNNNN.ply meshes (give a BOP models/ folder or a dataset root)")
    return out


def _given(folder: Path) -> tuple[str, dict[int, dict]]:
    """The symmetries the folder already declares: the geometric file, else models_info.json."""
    from ..datasets.bop import GEOMETRIC_SYMMETRIES_FILE
    from ..fileio import load_json

    for name in (GEOMETRIC_SYMMETRIES_FILE, "models_info.json"):
        if (folder / name).is_file():
            return name, {int(k): v for k, v in load_json(folder / name).items()}
    return "", {}


@posekit_command(
    "symmetries",
    examples=[
        "posekit symmetries --dataset data/ycbv-like",
        "posekit symmetries --models ~/bop/ycbv/models --json -        # a bare models/ folder",
        "posekit symmetries --dataset data/ycbv-like --json data/ycbv-like/models/models_symmetries_geometric.json",
    ],
)
@dataset_option(required=False, help="BOP dataset folder: the meshes of its models/.")
@click.option("--models", "models_dir", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              metavar="DIR", help="Instead of --dataset: a bare BOP models/ folder (obj_NNNNNN.ply, models_info.json).")
@click.option("--tolerance", type=float, default=0.01,
              help="Accepted surface distance after the rotation, times the diameter.")
@click.option("--samples", type=click.IntRange(min=10), default=2000, metavar="N", help="Surface samples tested per mesh.")
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path), default=None, metavar="FILE",
              help="JSON file to also write them to, in models_info form (e.g. "
                   "models/models_symmetries_geometric.json); '-' prints the JSON.")
@quiet_option()
def command(dataset: Path | None, models_dir: Path | None, tolerance: float, samples: int, json_out: Path | None,
            quiet: bool) -> None:
    """Find each mesh's rotational symmetries from its shape alone and print them per object.

    The 'declared' column compares with models_symmetries_geometric.json
    (or models_info.json) when the folder has one.
    """
    from ..fileio import load_json
    from ..datasets.bop import check_diameter
    from ..datasets.ply import read_mesh
    from ..errors import PosekitError
    from ..fileio import atomic_write
    from ..symmetry_detect import find_symmetries, mesh_diameter, same_symmetries

    if (dataset is None) == (models_dir is None):
        raise PosekitError("give exactly one of --dataset DIR or --models DIR")
    if not 0 < tolerance < 1:
        raise PosekitError(f"--tolerance {tolerance}: give a fraction of the diameter in (0, 1), e.g. 0.01")
    if json_out is not None and str(json_out) != "-":
        check_out_file(json_out, "JSON file")
    from ..datasets.bop import find_models_folder, models_folder_of

    folder = dataset / find_models_folder(dataset) if dataset is not None else models_folder_of(models_dir)
    files = _mesh_files(folder)
    info = {int(k): v for k, v in load_json(folder / "models_info.json").items()} \
        if (folder / "models_info.json").is_file() else {}
    source, given = _given(folder)
    found: dict[int, dict] = {}
    rows = []
    for obj_id, path in progress(files.items(), quiet=quiet, desc="symmetries", unit="obj"):
        mesh = read_mesh(path)
        given_diameter = info.get(obj_id, {}).get("diameter")
        if given_diameter:
            diameter = float(given_diameter)
            check_diameter(folder / "models_info.json", obj_id, path, mesh.vertices, diameter)
        else:
            diameter = mesh_diameter(mesh.vertices)
        result = find_symmetries(mesh.vertices, mesh.faces, diameter=diameter, tolerance=tolerance,
                                 n_samples=samples)
        found[obj_id] = result.spec()
        declared = ""
        if obj_id in given:
            same = same_symmetries(found[obj_id], given[obj_id], diameter)
            declared = "same" if same else "differs"
        rows.append((obj_id, f"{diameter:.1f}", result.describe(), declared))
    header = ("obj_id", "diameter_mm", "symmetries", f"declared ({source})" if source else "declared")
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(4)]
    for r in [header, *rows]:
        click.echo("  ".join(str(v).ljust(w) for v, w in zip(r, widths)).rstrip())
    if json_out is not None:
        text = json.dumps({str(k): v for k, v in found.items()}, indent=2)
        if str(json_out) == "-":
            click.echo(text)
        else:
            atomic_write(json_out, text + "\n")
            click.echo(f"wrote {json_out}", err=True)
