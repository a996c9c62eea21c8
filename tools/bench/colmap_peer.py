#!/usr/bin/env python3
"""COLMAP self-calibrating SfM peer (via pycolmap), for benchmarking.

Usage:
    python3 colmap_peer.py IMAGES_DIR --work WORKDIR [--threads N]
                           [--camera-model SIMPLE_RADIAL]

Runs SIFT feature extraction (CPU), exhaustive matching and incremental
mapping with ONE shared camera for all images, inside WORKDIR
(WORKDIR/database.db, WORKDIR/sparse/). Prints exactly one JSON object on
stdout; all logging (Python and COLMAP's C++ glog / std::cout) goes to stderr.

Tested with pycolmap 4.2.1 (COLMAP 4.x API: extract_features /
match_exhaustive / incremental_mapping, FeatureExtractionOptions.sift,
ImageReaderOptions, CameraMode.SINGLE, Image.cam_from_world() method).
"""

import argparse
import json
import os
import sys
import time

IMAGE_EXTS = (".png", ".jpg", ".jpeg")


def log(*args):
    print(*args, file=sys.stderr, flush=True)


def redirect_stdout_to_stderr():
    """Point fd 1 at stderr so C++ output cannot pollute stdout.

    Returns a writable file object on the original stdout for the JSON.
    """
    sys.stdout.flush()
    saved_fd = os.dup(1)
    os.dup2(2, 1)
    real_stdout = os.fdopen(saved_fd, "w")
    sys.stdout = sys.stderr
    return real_stdout


def list_images(images_dir):
    return sorted(
        f
        for f in os.listdir(images_dir)
        if f.lower().endswith(IMAGE_EXTS)
        and os.path.isfile(os.path.join(images_dir, f))
    )


def set_if_has(obj, name, value):
    if hasattr(obj, name):
        setattr(obj, name, value)


def run(args, image_names):
    import numpy as np
    import pycolmap

    images_dir = os.path.abspath(args.images_dir)
    work = os.path.abspath(args.work)
    os.makedirs(work, exist_ok=True)
    db_path = os.path.join(work, "database.db")
    sparse_dir = os.path.join(work, "sparse")
    if os.path.exists(db_path):
        os.remove(db_path)  # start from a fresh database every run
    os.makedirs(sparse_dir, exist_ok=True)

    device = pycolmap.Device.cpu
    if args.seed >= 0:
        pycolmap.set_random_seed(args.seed)

    # --- feature extraction: SIFT on CPU, one shared camera -------------
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = args.camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = args.threads
    set_if_has(extraction, "use_gpu", False)
    extraction.sift.max_num_features = args.max_num_features
    log(f"[colmap_peer] extracting features ({len(image_names)} images)")
    pycolmap.extract_features(
        db_path,
        images_dir,
        image_names=image_names,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=extraction,
        device=device,
    )

    # --- exhaustive matching --------------------------------------------
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = args.threads
    set_if_has(matching, "use_gpu", False)
    log("[colmap_peer] exhaustive matching")
    pycolmap.match_exhaustive(db_path, matching_options=matching, device=device)

    # --- incremental mapping --------------------------------------------
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads = args.threads
    if args.seed >= 0:
        mapping.random_seed = args.seed
    log("[colmap_peer] incremental mapping")
    recs = pycolmap.incremental_mapping(db_path, images_dir, sparse_dir, options=mapping)
    if not recs:
        return {"registered": 0, "error": "incremental mapping produced no reconstruction"}

    # largest reconstruction by number of registered images
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    n_reg = rec.num_reg_images()
    if n_reg == 0:
        return {"registered": 0, "error": "largest reconstruction has no registered images"}

    # One shared camera is expected; take the camera of the registered images.
    reg_ids = sorted(rec.reg_image_ids())
    cam_ids = sorted({rec.images[i].camera_id for i in reg_ids})
    cam = rec.cameras[cam_ids[0]]
    params = [float(p) for p in cam.params]
    f_idx = list(cam.focal_length_idxs())
    pp_idx = list(cam.principal_point_idxs())
    extra_idx = list(cam.extra_params_idxs())
    if len(f_idx) == 1:
        focal = params[f_idx[0]]
    else:  # fx, fy models: report the mean as f, plus both
        focal = float(np.mean([params[i] for i in f_idx]))

    centers = {}
    cfw = {}
    for iid in sorted(reg_ids, key=lambda i: rec.images[i].name):
        img = rec.images[iid]
        pose = img.cam_from_world()
        m = np.asarray(pose.matrix(), dtype=float)  # 3x4 [R|t]
        R, t = m[:, :3], m[:, 3]
        c = -R.T @ t  # camera centre in world frame (== img.projection_center())
        centers[img.name] = [float(v) for v in c]
        cfw[img.name] = [[float(v) for v in row] for row in m]

    out = {
        "registered": int(n_reg),
        "images": len(image_names),
        "focal_px": focal,
        "cx": params[pp_idx[0]] if pp_idx else None,
        "cy": params[pp_idx[1]] if len(pp_idx) > 1 else None,
        "k": params[extra_idx[0]] if extra_idx else None,
        "points": int(rec.num_points3D()),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        "camera_model": cam.model.name,
        "camera_params": params,
        "num_cameras": len(cam_ids),
        "num_reconstructions": len(recs),
        "width": int(cam.width),
        "height": int(cam.height),
    }
    if len(f_idx) > 1:
        out["focal_px_xy"] = [params[i] for i in f_idx]
    if len(extra_idx) > 1:
        out["extra_params"] = [params[i] for i in extra_idx]
    # every model COLMAP kept (multiple_models=True may keep overlapping ones)
    models = []
    for key, r in sorted(recs.items()):
        cams = [[float(p) for p in c.params] for c in r.cameras.values()]
        models.append({
            "id": int(key),
            "registered": int(r.num_reg_images()),
            "points": int(r.num_points3D()),
            "camera_params": cams[0] if len(cams) == 1 else cams,
        })
    out["models"] = models
    out["camera_centers"] = centers
    out["cam_from_world"] = cfw
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("images_dir")
    ap.add_argument("--work", required=True, help="work dir (database.db, sparse/)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--camera-model", default="SIMPLE_RADIAL")
    ap.add_argument("--max-num-features", type=int, default=8192)
    ap.add_argument("--seed", type=int, default=-1,
                    help="RANSAC/mapper random seed (default -1: COLMAP's default)")
    args = ap.parse_args()

    real_stdout = redirect_stdout_to_stderr()
    t0 = time.perf_counter()
    image_names = []
    version = None
    try:
        import pycolmap

        version = getattr(pycolmap, "__version__", None)
        image_names = list_images(args.images_dir)
        if not image_names:
            raise RuntimeError(f"no png/jpg images in {args.images_dir}")
        out = run(args, image_names)
    except Exception as e:  # mapping (or anything) failed: still emit JSON
        log(f"[colmap_peer] error: {type(e).__name__}: {e}")
        out = {"registered": 0, "error": f"{type(e).__name__}: {e}"}
    seconds = time.perf_counter() - t0
    out.setdefault("images", len(image_names))
    out["seconds"] = seconds
    out["pycolmap_version"] = version
    # keep the documented keys first, the bulky per-image dicts last
    order = ["registered", "images", "focal_px", "cx", "cy", "k", "points",
             "mean_reprojection_error_px", "seconds", "pycolmap_version"]
    tail = ["camera_centers", "cam_from_world"]
    ordered = {k: out[k] for k in order if k in out}
    ordered.update({k: v for k, v in out.items() if k not in order and k not in tail})
    ordered.update({k: out[k] for k in tail if k in out})
    real_stdout.write(json.dumps(ordered) + "\n")
    real_stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
