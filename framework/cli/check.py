"""``posekit check``: every input check of a run, on a whole dataset, before any run.

A run checks its own split before its first image and skips an image it cannot read. This
command does it for every split at once, and reads every image's camera entry, so that a
downloaded or hand-made dataset shows all its problems in one go, each naming its file.
"""
from __future__ import annotations

from pathlib import Path

import click

from ._common import dataset_option, posekit_command


def check_dataset(dataset_dir: Path, splits: tuple[str, ...] = ()) -> tuple[list[str], list[str]]:
    """(lines of what was checked, problems found), each problem one line naming its file.

    Checks the meshes of models/ and models_eval/ (diameter, unit, orientation), then per split
    (``splits``, default every split folder): each image's scene_camera.json entry (cam_K,
    depth_scale), and the depth and meshes against the ground truth (:meth:`BopSplit.check_depth_scale`).
    """
    from ..datasets import BopDataset
    from ..errors import DatasetError

    ds = BopDataset(dataset_dir)
    lines, problems = [], []
    for folder, load in ((ds.models_folder, ds.models), ("models_eval", ds.models_eval)):
        if folder == "models_eval" and not (ds.root / folder).is_dir():
            continue
        try:
            models = load()
        except DatasetError as exc:
            problems.append(str(exc))
            continue
        sizes = [m.diameter for m in models.values()]
        lines.append(f"{folder}: {len(models)} objects, diameters {min(sizes):.1f}-{max(sizes):.1f} mm, "
                     "none inside out")
    for name in splits or tuple(ds.splits):
        try:
            split = ds.split(name)
            keys = split.image_keys()
        except DatasetError as exc:
            problems.append(str(exc))
            continue
        bad, first_of_scene = [], {}
        for sid, im in keys:
            try:
                split.camera(sid, im)
                first_of_scene.setdefault(sid, im)
            except DatasetError as exc:
                bad.append(str(exc))
        sized = []
        for sid, im in first_of_scene.items():  # the images' size against the camera's, once per scene
            try:
                split.frame(sid, im, depth_optional=True)  # a scene with no depth/ folder: said once, below
            except DatasetError as exc:
                sized.append(str(exc))
        for found, what in ((bad, "images"), (sized, "scenes")):
            if found:
                n = len(found) - 1
                more = f" (and {n} more {what if n > 1 else what[:-1]} like it)" if n else ""
                problems.append(found[0] + more)
        try:
            report = split.check_depth_scale(keys)
        except DatasetError as exc:
            # the first bad camera or image size stops the comparison too: said once
            if not (bad and str(exc) == bad[0]) and not (sized and "camera says" in str(exc)):
                problems.append(str(exc))
            continue
        source = ds.camera_file(split.path.name)
        head = (f"{name}: {len(keys)} images, {len(keys) - len(bad)} with a usable camera (image size from "
                f"{source.name if source is not None else 'the images'})")
        if report is None:
            lines.append(f"{head}; no ground truth to compare the depth and meshes with")
            continue
        depth = (f"depth {report.depth_ratio:.2f}x the ground truth's distance ({report.points} points)"
                 if report.depth_ratio is not None else "too little depth on the objects to compare")
        box = (f"meshes {report.box_size:.2f}x their bbox_obj, centres {report.box_offset:.2f} box sizes apart "
               f"({report.boxes} boxes)" if report.box_size is not None else "no bbox_obj to compare")
        lines.append(f"{head}; in images {report.images}: {depth}; {box}")
    return lines, problems


@posekit_command(
    "check",
    examples=[
        "posekit check --dataset ~/bop/lmo                 # every split",
        "posekit check --dataset data/lmo-like --split test --split val",
    ],
)
@dataset_option()
@click.option("--split", "splits", multiple=True, default=(), metavar="NAME", show_default="every split folder",
              help="Split to check (repeatable).")
def command(dataset: Path, splits: tuple[str, ...]) -> None:
    """Check a dataset's meshes, cameras and depth against its ground truth; list every problem found."""
    from ..errors import PosekitError

    lines, problems = check_dataset(dataset, splits)
    for line in lines:
        click.echo(f"ok: {line}")
    for problem in problems:
        click.echo(f"problem: {problem}", err=True)
    if problems:
        raise PosekitError(f"{len(problems)} problem{'s' if len(problems) > 1 else ''} in {dataset} (listed above)")
    click.echo(f"{dataset}: no problem found")
