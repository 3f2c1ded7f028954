"""``posekit show``: one picture of a dataset image with its depth, masks and ground-truth poses."""
from __future__ import annotations

from pathlib import Path

import click

from ._common import (
    check_png_file,
    dataset_option,
    out_option,
    posekit_command,
    split_option,
    write_png,
)


def render_overview(dataset_dir: Path, split: str, scene: int | None, image: int | None,
                    detections: Path | None = None, min_score: float = 0.3):
    """(picture (H, W, 3) uint8, (scene_id, im_id)) for one image of a BOP split.

    The picture tiles four panels: RGB, depth colour map, visible masks, and the
    GT pose of each instance as the projected outline of its model. ``detections``
    (a detections file) adds a fifth: the image's detections scoring at least
    ``min_score``, green where one finds a GT instance of its object (mask IoU >= 0.5,
    each instance found once, best score first), red where not.
    """
    from .. import viz
    from ..datasets import BopDataset
    from ..errors import DatasetError

    ds = BopDataset(dataset_dir)
    sp = ds.split(split)
    keys = sp.image_keys()
    if scene is None:
        scene = keys[0][0]
    in_scene = [im for sid, im in keys if sid == scene]
    if not in_scene:
        raise DatasetError(f"{sp.path}: no scene {scene} (scenes: {', '.join(map(str, sp.scene_ids))})")
    if image is None:
        image = in_scene[0]
    if image not in in_scene:
        raise DatasetError(f"{sp.path}: scene {scene} has no image {image} (images {in_scene[0]}..{in_scene[-1]})")
    frame = sp.frame(scene, image, depth_optional=True)  # an RGB-only split: its depth panel says "none"
    gts = sp.gt(scene, image)
    models = ds.models() if gts else {}
    colors = viz.palette(max(len(gts), 1))
    masks = [sp.mask(scene, image, g.gt_index) for g in gts]
    poses = frame.rgb
    for g, col in zip(gts, colors):
        poses = viz.draw_pose(poses, models[g.obj_id].mesh, g.pose, frame.camera, tuple(int(c) for c in col), 2)
    depth = frame.depth[frame.depth > 0]
    dlabel = f"depth {depth.min():.0f}-{depth.max():.0f} mm" if depth.size else "depth (none)"
    ids = " ".join(str(g.obj_id) for g in gts)
    panels = [frame.rgb, viz.depth_colormap(frame.depth), viz.overlay_masks(frame.rgb, masks, 0.55, colors), poses]
    labels = [f"{ds.name} {split} scene {scene} image {image}", dlabel,
              f"visible masks ({len(masks)})", f"GT poses: obj {ids}" if ids else "GT poses: none"]
    if detections is not None:
        from ..detections_io import read_detections

        dets = sorted((d for d in read_detections(detections)[0].get((scene, image), []) if d.score >= min_score),
                      key=lambda d: -d.score)
        right = _matches(dets, [(g.obj_id, m) for g, m in zip(gts, masks)])
        panels.append(viz.draw_detections(frame.rgb, dets, right))
        labels.append(f"detections >= {min_score:g}: {sum(right)} right, {len(dets) - sum(right)} wrong")
    return viz.tile(panels, 2, labels), (scene, image)


def _matches(dets, gts) -> list[bool]:
    """Per detection (best first): whether it takes a not yet taken GT (obj_id, mask) of its object at IoU >= 0.5."""
    taken, out = set(), []
    for d in dets:
        hit = False
        for i, (obj_id, mask) in enumerate(gts):
            if i in taken or obj_id != d.obj_id:
                continue
            union = (mask | d.mask).sum()
            if union and (mask & d.mask).sum() / union >= 0.5:
                taken.add(i)
                hit = True
                break
        out.append(hit)
    return out


@posekit_command(
    "show",
    examples=[
        "posekit show --dataset data/lmo-like                      # the test split's first image",
        "posekit show --dataset data/lmo-like --split val --scene 1 --image 3 --out pic.png",
        "posekit show --dataset data/lmo-photos --image 3 --detections d.json   # right and wrong detections",
    ],
)
@dataset_option()
@split_option()
@click.option("--scene", type=int, default=None, metavar="ID", show_default="the split's first",
              help="Scene id.")
@click.option("--image", type=int, default=None, metavar="ID", show_default="the scene's first", help="Image id.")
@out_option(help="PNG file to write the picture to.", default=None,
            show_default="show_DATASET_SPLIT_SCENE_IMAGE.png here")
@click.option("--detections", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              metavar="FILE", help="A detections file (`posekit detect --out`): adds a panel of the image's "
                                   "detections, green where right (mask IoU >= 0.5 with its object's GT), red where "
                                   "wrong.")
@click.option("--min-score", type=click.FloatRange(0, 1), default=0.3, show_default=True,
              help="With --detections: the lowest score drawn.")
def command(dataset: Path, split: str, scene: int | None, image: int | None, out: Path | None,
            detections: Path | None, min_score: float) -> None:
    """Write a picture of one dataset image: RGB, depth, visible masks and GT pose outlines."""
    if out is not None:
        check_png_file(out, "--out")
    picture, (scene, image) = render_overview(dataset, split, scene, image, detections, min_score)
    if out is None:
        out = Path(f"show_{dataset.resolve().name}_{split}_{scene:06d}_{image:06d}.png")
    write_png(out, picture)
    click.echo(str(out))
