"""Referee: answers questions with the official nuscenes-devkit. Runs in the devkit venv (numpy < 2).

Usage: ``python referee.py`` with a JSON request on stdin, one JSON answer on stdout. Requests:
``{"op": "splits"}``; ``{"op": "read", "dataroot", "version", "eval_set" | "scenes"}`` (the key-frame
LIDAR_TOP scans in the devkit's order, with points and fine and coarse labels);
``{"op": "evaluate", "dataroot", "version", "results", "eval_set"}`` (validate_submission + LidarSegEval).
"""

import contextlib
import io
import json
import sys

import numpy as np


def _nusc(req):
    from nuscenes import NuScenes

    with contextlib.redirect_stdout(io.StringIO()):
        return NuScenes(version=req["version"], dataroot=req["dataroot"], verbose=False)


def _sample_tokens(nusc, req):
    if "eval_set" in req:
        from nuscenes.eval.lidarseg.utils import get_samples_in_eval_set

        return get_samples_in_eval_set(nusc, req["eval_set"])
    by_name = {s["name"]: s for s in nusc.scene}
    tokens = []
    for name in req["scenes"]:
        tok = by_name[name]["first_sample_token"]
        while tok:
            tokens.append(tok)
            tok = nusc.get("sample", tok)["next"]
    return tokens


def read(req):
    import os

    from nuscenes.eval.lidarseg.utils import LidarsegClassMapper
    from nuscenes.utils.data_classes import LidarPointCloud
    from nuscenes.utils.data_io import load_bin_file

    nusc = _nusc(req)
    mapper = LidarsegClassMapper(nusc) if hasattr(nusc, "lidarseg") else None
    scans = []
    for sample_token in _sample_tokens(nusc, req):
        sd_token = nusc.get("sample", sample_token)["data"]["LIDAR_TOP"]
        sd = nusc.get("sample_data", sd_token)
        pc = LidarPointCloud.from_file(os.path.join(nusc.dataroot, sd["filename"]))
        scan = {"token": sd_token, "points": pc.points.T.astype(np.float64).tolist()}
        if mapper is not None:
            fine = load_bin_file(os.path.join(nusc.dataroot, nusc.get("lidarseg", sd_token)["filename"]))
            with contextlib.redirect_stdout(io.StringIO()):
                coarse = mapper.convert_label(fine)
            scan.update(fine=fine.astype(int).tolist(), coarse=np.asarray(coarse).astype(int).tolist())
        scans.append(scan)
    return {
        "scans": scans,
        "coarse_names": None
        if mapper is None
        else {int(v): k for k, v in mapper.coarse_name_2_coarse_idx_mapping.items()},
    }


def evaluate(req):
    from nuscenes.eval.lidarseg.evaluate import LidarSegEval
    from nuscenes.eval.lidarseg.validate_submission import validate_submission

    nusc = _nusc(req)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            validate_submission(nusc, req["results"], req["eval_set"], verbose=False)
    except AssertionError as exc:
        return {"valid": False, "error": str(exc)}
    with contextlib.redirect_stdout(io.StringIO()):
        res = LidarSegEval(nusc, req["results"], req["eval_set"], verbose=False).evaluate()
    per_class = {k: (None if np.isnan(v) else float(v)) for k, v in res["iou_per_class"].items()}
    return {"valid": True, "miou": float(res["miou"]), "iou_per_class": per_class}


def splits(req):
    from nuscenes.utils.splits import create_splits_scenes

    return {"splits": create_splits_scenes(verbose=False)}


if __name__ == "__main__":
    request = json.load(sys.stdin)
    answer = {"read": read, "evaluate": evaluate, "splits": splits}[request["op"]](request)
    json.dump(answer, sys.stdout)
