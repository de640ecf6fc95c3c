"""Import a SyncViolinist BVH into Blender, headless or from Blender's Text Editor, with the options the
file is written for (README: *BVH into Blender*), and optionally report the bones' heads.

    blender -b --factory-startup --python import_bvh.py -- take.bvh [--save take.blend]
        [--heads heads.json --frames 0,100,200]

Forward −Z, Up Y (the file is Y up, the performer facing +Z) and Scale 0.01: Blender units are metres,
Z up, the performer facing −Y; Blender's (x, y, z) is the native (−x, −y, z). The scene takes the file's
frame rate and length; the file's first frame is Blender's frame 1. ``--heads`` writes, per asked file
frame, each bone's head in world space (``matrix_world @ pose_bone.head``), metres.

Debian's Blender 3.4 BVH importer opens the file with mode "rU", which its Python 3.11 refuses: ``open``
is wrapped here to drop the "U".
"""

import builtins
import json
import sys

_open = builtins.open


def _open_without_u(file, mode="r", *args, **kwargs):
    if isinstance(mode, str) and "U" in mode:
        mode = mode.replace("U", "") or "r"
    return _open(file, mode, *args, **kwargs)


builtins.open = _open_without_u

import bpy  # noqa: E402  (Blender's own module, after the wrap)


def main(argv):
    args = argv[argv.index("--") + 1:] if "--" in argv else []
    if not args:
        raise SystemExit("usage: blender -b --python import_bvh.py -- take.bvh [--save F.blend] "
                         "[--heads F.json --frames 0,10,…]")
    path, opts = args[0], dict(zip(args[1::2], args[2::2], strict=False))
    for ob in list(bpy.data.objects):  # the factory scene's cube, camera and light
        bpy.data.objects.remove(ob)
    bpy.ops.import_anim.bvh(filepath=path, global_scale=0.01, axis_forward="-Z", axis_up="Y",
                            rotate_mode="NATIVE", update_scene_fps=True, update_scene_duration=True)
    arm = bpy.context.view_layer.objects.active
    scene = bpy.context.scene
    if "--heads" in opts:
        frames = [int(f) for f in opts.get("--frames", "0").split(",")]
        res = {"fps": scene.render.fps / scene.render.fps_base, "frame_start": scene.frame_start,
               "frame_end": scene.frame_end, "frames": {}}
        for f in frames:
            scene.frame_set(f + 1)
            res["frames"][str(f)] = {pb.name: list(arm.matrix_world @ pb.head) for pb in arm.pose.bones}
        with _open(opts["--heads"], "w") as fh:
            json.dump(res, fh)
    if "--save" in opts:
        bpy.ops.wm.save_as_mainfile(filepath=opts["--save"])


main(sys.argv)
