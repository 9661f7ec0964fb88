"""Step 1, prepare an object: load, validate, clean and centre its mesh; sample W_obj.

``python -m nbv.prepare object=NAME io.out=results/<preset>/objects/NAME [experiment=quick]``
writes ``mesh.ply`` (canonical frame, metres), ``surface.npz`` (``points`` float32 (N, 3): the
dense reference sample W_obj) and ``info.json``. A bad mesh fails with a message naming the file
and nothing is written.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from .. import tracking
from ..app import Timer, clean_errors, hydra_app, need, to_dict
from ..io import NBVError, atomic_path, save_npz, sha256_file, short_write, write_json
from ..checks import check_data_config, check_objects
from ..geometry.mesh import (check_fits_viewsphere, load_mesh, o3d, object_scale, resolve_object,
                             sample_surface)
from ..geometry.poses import pose_rotation, posed, split_pose, turns_face


def prepare(cfg: DictConfig) -> dict:
    name = need(cfg, "object")
    out = Path(need(cfg, "io.out"))
    check_objects(cfg)
    check_data_config(cfg)
    t = Timer()
    base, pose = split_pose(name)
    src = resolve_object(base, cfg.objects.source, cfg.objects.dir)
    with tracking.job_run("prepare", cfg.preset, to_dict(cfg), {"object": name},
                          enabled=cfg.tracking, journal=True) as run:
        with t("load"):
            scale = object_scale(base, cfg.objects.source, cfg.objects.get("scale"))
            mesh = load_mesh(src, scale=scale,
                             auto_extent=float(cfg.objects.get("auto_extent") or 0.166))
            factor = mesh.scale
            rot = pose_rotation(name, int(cfg.seed), turns_face(name, cfg.objects))
            if pose:
                mesh, shift = posed(mesh, rot)
            reach = check_fits_viewsphere(mesh, src, float(cfg.viewsphere.radius),
                                          float(cfg.viewsphere.min_clearance), scale)
        with t("sample"):
            W = sample_surface(mesh, float(cfg.oracle.surface_spacing), seed=int(cfg.seed))
        info = {"object": name, "source": str(src), "source_sha256": sha256_file(src),
                "vertices": len(mesh.vertices), "triangles": len(mesh.triangles),
                "watertight": mesh.watertight, "removed_components": mesh.removed_components,
                "removed_faces": mesh.removed_faces, "extent_m": mesh.extent.round(6).tolist(),
                "offset_m": mesh.offset.round(6).tolist(), "area_m2": round(mesh.area(), 8),
                "surface_points": len(W), "surface_spacing_m": float(cfg.oracle.surface_spacing),
                "frame": "bounding-box centre at the origin, metres, z up as in the file"
                         + (f"; pose {pose}: rotated by pose_rotation" if pose else ""),
                "object_base": base, "pose": pose, "pose_rotation": rot.round(9).tolist(),
                "scale": factor, "scale_option": scale, "bounding_radius_m": round(reach, 6)}
        with t("write"):
            m = mesh.to_o3d()
            with atomic_path(out / "mesh.ply") as tmp:
                # Open3D may report success for a file it could not finish (a full disk, a file
                # size limit): read it back
                ok = o3d().io.write_triangle_mesh(str(tmp), m, write_ascii=False)
                back = o3d().io.read_triangle_mesh(str(tmp), enable_post_processing=False) \
                    if ok else None
                if back is None or (len(back.vertices), len(back.triangles)) != \
                        (len(m.vertices), len(m.triangles)):
                    raise NBVError(f"writing {out / 'mesh.ply'}: {short_write(tmp)}")
            save_npz(out / "surface.npz", points=W)
            write_json(out / "info.json", info)
        if run:
            run.metrics({"surface_points": len(W), "triangles": len(mesh.triangles),
                         "watertight": float(mesh.watertight), "area_m2": info["area_m2"],
                         **{f"seconds_{k}": v for k, v in t.seconds.items()}})
            run.artifact(out / "info.json")
    return info


@hydra_app
@clean_errors
def main(cfg: DictConfig) -> None:
    info = prepare(cfg)
    print(f"prepared {info['object']}: {info['triangles']} faces, watertight={info['watertight']}, "
          f"{info['surface_points']} surface points")


if __name__ == "__main__":
    main()
