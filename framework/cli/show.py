"""``posekit show``: one picture of a dataset image with its depth, masks and ground-truth poses."""
from __future__ import annotations

from pathlib import Path

import click


def render_overview(dataset_dir: Path, split: str, scene: int | None, image: int | None):
    """(picture (H, W, 3) uint8, (scene_id, im_id)) for one image of a BOP split.

    The picture tiles four panels: RGB, depth colour map, visible masks, and the
    GT pose of each instance as the projected outline of its model.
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
    frame = sp.frame(scene, image)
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
    return viz.tile(panels, 2, labels), (scene, image)


@click.command("show")
@click.argument("dataset", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--split", default="test", show_default=True, help="split folder (test, val, train_pbr, ...)")
@click.option("--scene", type=int, default=None, help="scene id (default: the first)")
@click.option("--image", type=int, default=None, help="image id (default: the scene's first)")
@click.option("--out", "out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="PNG to write (default: show_DATASET_SPLIT_SCENE_IMAGE.png here)")
def command(dataset: Path, split: str, scene: int | None, image: int | None, out: Path | None) -> None:
    """Write a picture of one image of DATASET: RGB, depth, visible masks and GT pose outlines."""
    import cv2

    picture, (scene, image) = render_overview(dataset, split, scene, image)
    if out is None:
        out = Path(f"show_{dataset.resolve().name}_{split}_{scene:06d}_{image:06d}.png")
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), picture[:, :, ::-1]):
        raise click.ClickException(f"{out}: cannot write the picture (is the extension .png?)")
    click.echo(str(out))
