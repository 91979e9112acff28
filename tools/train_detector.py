"""Train the crack YOLOv8-seg model from image+mask folders and ship it as ONNX.

Needs the optional ``train`` extra (Ultralytics, torch); nothing on the rover imports this.

    python -m tools.train_detector --data ../shared/data/cfd --epochs 80 --imgsz 480 \
        --work work-tmp/train --out vision/models/crack-yolov8n-seg.onnx

Steps: a fixed seeded split (recorded in ``models/split.json``), conversion of the semantic
masks to YOLO polygons (tools.crack_labels), training from the architecture definition (no
pretrained weights exist offline), ONNX export, and a model-card entry.
Loss options of the method (tools.yolo_losses): ``--width-dice ALPHA`` and ``--orient-proto W``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import time
from pathlib import Path

import cv2

from tools.crack_labels import LabelOptions, mask_to_polygons, read_mask, yolo_label_lines
from vision.datasplit import DatasetSplit, labelled_pairs, load_split


def build_yolo_dataset(splits: list[DatasetSplit], work_dir: Path, opts: LabelOptions,
                       crack_free_copies: bool = False) -> Path:
    """Write images/labels of every dataset in the Ultralytics layout; returns the dataset yaml.

    Files are named ``<dataset>__<stem>`` (the sampler weighs by that prefix).
    ``crack_free_copies`` adds, for every training photo, the same photo with its crack painted
    out (drivers.sim.road.remove_crack) and an empty label: sound pavement, which every labelled
    photo lacks and a rover mostly drives over."""
    from drivers.sim.road import remove_crack
    root = work_dir / "dataset"
    if root.exists():
        shutil.rmtree(root)
    counts = {}
    for part in ("train", "val"):
        (root / "images" / part).mkdir(parents=True)
        (root / "labels" / part).mkdir(parents=True)
        for split in splits:
            for img_path, mask_path in labelled_pairs(split, part):
                name = f"{split.name}__{img_path.stem}"
                mask = read_mask(mask_path)
                image = cv2.imread(str(img_path), cv2.IMREAD_COLOR)
                if image is None:
                    raise SystemExit(f"cannot read photo {img_path}")
                if image.shape[:2] != mask.shape:
                    raise SystemExit(f"{mask_path}: mask is {mask.shape[1]}x{mask.shape[0]}, "
                                     f"its photo {image.shape[1]}x{image.shape[0]}")
                h, w = mask.shape
                lines = yolo_label_lines(mask_to_polygons(mask, opts), w, h)
                counts[(split.name, part)] = counts.get((split.name, part), 0) + 1
                shutil.copy(img_path, root / "images" / part / f"{name}{img_path.suffix}")
                (root / "labels" / part / f"{name}.txt").write_text("\n".join(lines) + ("\n" if lines else ""))
                if crack_free_copies and part == "train":
                    clean = remove_crack(image, mask)
                    cv2.imwrite(str(root / "images" / part / f"{name}_sound.png"), clean)
                    (root / "labels" / part / f"{name}_sound.txt").write_text("")
    yaml_path = root / "data.yaml"
    yaml_path.write_text(f"path: {root.resolve()}\ntrain: images/train\nval: images/val\nnames:\n  0: crack\n")
    print("dataset:", ", ".join(f"{n} {p} {c}" for (n, p), c in sorted(counts.items())))
    return yaml_path


def parse_shares(text: str) -> dict[str, float]:
    """``cfd=0.5,deepcrack=0.5`` -> shares summing to 1."""
    out = {}
    for item in filter(None, text.split(",")):
        name, _, v = item.partition("=")
        try:
            out[name.strip()] = float(v)
        except ValueError:
            raise SystemExit(f"--share: {item!r} is not NAME=NUMBER") from None
        if not (out[name.strip()] > 0):
            raise SystemExit(f"--share: {item!r} must be positive")
    total = sum(out.values())
    return {k: v / total for k, v in out.items()}


def train(args: argparse.Namespace) -> dict:
    os.environ.setdefault("YOLO_OFFLINE", "1")
    os.environ.setdefault("YOLO_VERBOSE", "True")
    import torch
    from tools.yolo_losses import CrackSegTrainer, LossOptions

    from vision.detector_calibration import settings_path
    torch.set_num_threads(args.threads)
    # Ultralytics resets torch to cpu_count - 1 threads when it selects the CPU (1 on a
    # 2-core machine), which halved training speed here: make it use what we asked for.
    import ultralytics.utils.torch_utils as yolo_torch_utils
    yolo_torch_utils.NUM_THREADS = args.threads
    all_splits = load_split(args.split)
    names = [n for n in (args.datasets.split(",") if args.datasets else all_splits) if n]
    unknown = [n for n in names if n not in all_splits]
    if unknown:
        raise SystemExit(f"{args.split}: no dataset {unknown[0]!r} (has {', '.join(all_splits)})")
    splits = [all_splits[n] for n in names]
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    data_yaml = build_yolo_dataset(splits, work,
                                   LabelOptions(dilate_px=args.dilate_px, max_length_px=args.max_length_px,
                                                dilate_thin_only=args.dilate_thin_only,
                                                wide_half_width_px=args.wide_half_width_px),
                                   crack_free_copies=args.crack_free_copies)
    loss_opts = LossOptions(width_dice_alpha=args.width_dice, width_dice_weight=args.width_dice_weight,
                            orient_proto_weight=args.orient_proto, blur_p=args.blur_p,
                            presence_target=args.presence_target, colour_p=args.colour_p,
                            dataset_share=parse_shares(args.share) if args.share else {},
                            sound_share=args.sound_share, epoch_images=args.epoch_images)
    CrackSegTrainer.loss_options = loss_opts
    overrides = dict(
        model=args.arch, data=str(data_yaml), task="segment", epochs=args.epochs, imgsz=args.imgsz,
        batch=args.batch, workers=args.workers, device="cpu", pretrained=args.arch if args.arch.endswith(".pt") else False, amp=False, plots=False,
        val=args.val, save_period=args.save_period, project=str(work.resolve()), name=args.name, exist_ok=True, seed=args.seed,
        deterministic=False, mask_ratio=4, overlap_mask=True, close_mosaic=args.close_mosaic, time=args.hours or None,
        # strong augmentation: any orientation, flips, brightness/contrast, scale and crops (mosaic)
        fliplr=0.5, flipud=0.5, degrees=180.0, translate=0.1, scale=args.scale, shear=2.0,
        hsv_h=0.0, hsv_s=0.3, hsv_v=0.5, mosaic=args.mosaic, mixup=0.0, copy_paste=0.0,
        optimizer="AdamW", lr0=args.lr0, cos_lr=True, warmup_epochs=args.warmup_epochs,
        warmup_bias_lr=args.warmup_bias_lr,
        patience=0, verbose=True,
    )
    t0 = time.time()
    trainer = CrackSegTrainer(overrides=overrides)
    trainer.train()
    train_s = time.time() - t0
    best = Path(trainer.last)
    from ultralytics import YOLO
    onnx_path = Path(YOLO(str(best)).export(format="onnx", imgsz=args.imgsz, opset=17, simplify=True,
                                             dynamic=False))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(onnx_path, out)
    # the old decode settings were made for the previous file: YoloSegModel would refuse the pair
    settings_path(out).unlink(missing_ok=True)
    print(f"{out}: now fit its decode settings: python -m tools.calibrate_detector --model {out}")
    record = {
        "model": str(out), "arch": args.arch, "imgsz": args.imgsz, "epochs": int(trainer.epochs), "hours_budget": args.hours,
        "batch": args.batch, "train_seconds": round(train_s, 1), "loss": loss_opts.__dict__, "lr0": args.lr0, "mosaic": args.mosaic, "warmup_epochs": args.warmup_epochs, "warmup_bias_lr": args.warmup_bias_lr,
        "dilate_px": args.dilate_px, "crack_free_copies": args.crack_free_copies,
        "presence_target": args.presence_target, "datasets": names, "share": args.share,
        "epoch_images": args.epoch_images, "dilate_thin_only": args.dilate_thin_only, "hardware": f"{platform.processor() or platform.machine()}, "
        f"{args.threads} torch threads, CPU only", "torch": torch.__version__,
        "bytes": out.stat().st_size,
    }
    print(json.dumps(record))
    return {"split": {n: all_splits[n] for n in names}, "record": record}


def write_model_card(path: Path, record: dict, split: dict[str, DatasetSplit], bench: dict | None, notes: str = "") -> None:
    """models/README.md: what the shipped model is, how it was made and how good it is."""
    lines = [
        "# Crack detector model card", "",
        f"`{Path(record['model']).name}`: YOLOv8n-seg ({record['arch']}, trained from the architecture "
        "definition, no pretrained weights), one class `crack`, Ultralytics-format ONNX "
        f"(opset 17, input 1x3x{record['imgsz']}x{record['imgsz']}), {record['bytes'] / 1e6:.1f} MB.", "",
        "## Data and split",
        "Seeded split, `models/split.json`: " + "; ".join(
            f"{s.name} (`{s.source}`, seed {s.seed}): {len(s.train)} train, {len(s.val)} held back"
            for s in split.values()) + ".",
        f"Labels: connected components of the masks, dilated {record['dilate_px']} px before contour "
        "tracing (CFD cracks are 1-3 px wide), components longer than 160 px split along their axis.", "",
        "## Recipe",
        f"`tools/train_detector.py`, image size {record['imgsz']}, {record['epochs']} epochs "
        f"(Ultralytics time budget {record.get('hours_budget', 0)} h), batch {record['batch']}, AdamW, "
        "cosine LR; augmentation: mosaic, flips both ways, rotation +-180 deg, scale 0.5, translate, "
        "HSV brightness/saturation, motion/defocus blur and sensor noise (p=0.3). "
        f"Loss options: {json.dumps(record['loss'])}; crack-free copies of the training photos: "
        f"{record.get('crack_free_copies', False)}.",
        "Decode settings (score calibration, mask threshold): fitted afterwards on the training split by "
        "`python -m tools.calibrate_detector`, written beside the model as `<model>.decode.json`.",
        f"Training time {record['train_seconds'] / 60:.1f} min on {record['hardware']} "
        f"(torch {record['torch']}; 2 cores shared with the team's jobs, niced).", "",
    ]
    if bench:
        lines += ["## Metrics on the held-back split (`python -m bench.bench_detect`)", "",
                  "| variant | P | R | F1 | IoU | P 2px | R 2px | F1 2px | IoU 2px |", "|---|---|---|---|---|---|---|---|---|"]
        for name in ["yolo", "classical"] + sorted(k for k in bench if k.startswith("yolo@")):
            m = bench[name]
            lines.append(f"| {name} | " + " | ".join(f"{m[k]:.3f}" for k in (
                "precision", "recall", "f1", "iou", "precision_tol2", "recall_tol2", "f1_tol2", "iou_tol2")) + " |")
        sp = bench["speed_1core"]
        lines += ["", f"One core (onnxruntime intra_op_num_threads=1): session {sp['session_ms']} ms, full predict "
                  f"{sp['predict_ms']} ms per 480x320 photo; classical {sp['classical_ms']} ms.", ""]
    if notes:
        lines += ["## Notes", notes, ""]
    path.write_text("\n".join(lines) + "\n")


def card_main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="train_detector card", description="(re)write models/README.md")
    ap.add_argument("--record", type=Path, required=True, help="training record JSON line (last one used)")
    ap.add_argument("--split", type=Path, default=Path("models/split.json"))
    ap.add_argument("--bench", type=Path, default=None, help="last JSON line of bench.bench_detect")
    ap.add_argument("--notes", type=Path, default=None, help="markdown notes appended to the card")
    ap.add_argument("--out", type=Path, default=Path("models/README.md"))
    a = ap.parse_args(argv)
    record = json.loads(a.record.read_text().strip().splitlines()[-1])
    bench = json.loads(a.bench.read_text().strip().splitlines()[-1]) if a.bench else None
    write_model_card(a.out, record, load_split(a.split), bench,
                     a.notes.read_text() if a.notes else "")
    return 0


def main(argv: list[str] | None = None) -> int:
    import sys
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["card"]:
        return card_main(argv[1:])
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--split", default="models/split.json",
                    help="split file naming each dataset's folder and its train/val photos (vision.datasplit)")
    ap.add_argument("--datasets", default="", help="comma-separated datasets of the split to train on (default all)")
    ap.add_argument("--share", default="", help="sampling shares per dataset, e.g. cfd=0.5,deepcrack=0.5 (default: every photo once)")
    ap.add_argument("--sound-share", type=float, default=0.25, help="share of painted-out copies within a dataset's draws")
    ap.add_argument("--epoch-images", type=int, default=0, help="photos drawn per epoch with --share (0 = dataset size)")
    ap.add_argument("--dilate-thin-only", action="store_true", help="grow only the thin parts of a label (wide cracks keep their width)")
    ap.add_argument("--wide-half-width-px", type=float, default=2.5,
                    help="with --dilate-thin-only: a part is wide (not grown) where its distance to background reaches this")
    ap.add_argument("--scale", type=float, default=0.5, help="Ultralytics scale gain: zoom 1 +- this")
    ap.add_argument("--val", action="store_true", help="score the validation photos after every epoch (logged, never used to choose)")
    ap.add_argument("--save-period", type=int, default=-1, help="keep a checkpoint every N epochs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--arch", default="yolov8n-seg.yaml", help="architecture definition (never weights)")
    ap.add_argument("--epochs", type=int, default=80)
    ap.add_argument("--hours", type=float, default=0.0, help="train for this wall time instead (Ultralytics `time`)")
    ap.add_argument("--close-mosaic", type=int, default=2, help="last epochs without mosaic")
    ap.add_argument("--mosaic", type=float, default=1.0,
                    help="mosaic probability (0 when fine-tuning weights that ended without mosaic)")
    ap.add_argument("--imgsz", type=int, default=480)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--lr0", type=float, default=0.002)
    ap.add_argument("--warmup-epochs", type=float, default=1.0,
                    help="learning-rate warm-up (0 when fine-tuning: Ultralytics starts the biases at --warmup-bias-lr)")
    ap.add_argument("--warmup-bias-lr", type=float, default=0.1)
    ap.add_argument("--dilate-px", type=int, default=2)
    ap.add_argument("--max-length-px", type=float, default=160.0)
    ap.add_argument("--width-dice", type=float, default=0.0, help="alpha of the width-weighted Dice (0 = off)")
    ap.add_argument("--width-dice-weight", type=float, default=1.0)
    ap.add_argument("--orient-proto", type=float, default=0.0, help="weight of the orientation-filtered prototype loss")
    ap.add_argument("--crack-free-copies", action="store_true",
                    help="add every training photo once more with its crack painted out, as sound pavement")
    ap.add_argument("--presence-target", action="store_true",
                    help="class target 1 at assigned anchors instead of their box IoU (see tools/yolo_losses)")
    ap.add_argument("--colour-p", type=float, default=0.0,
                    help="probability of the camera colour augmentation (white balance, gamma, vignetting)")
    ap.add_argument("--blur-p", type=float, default=0.3, help="probability of blur/noise augmentation")
    ap.add_argument("--work", default="work-tmp/train")
    ap.add_argument("--name", default="crack")
    ap.add_argument("--out", default="vision/models/crack-yolov8n-seg.onnx")
    ap.add_argument("--record-out", default=None, help="append the training record (JSON line) here")
    args = ap.parse_args(argv)
    result = train(args)
    if args.record_out:
        with open(args.record_out, "a") as f:
            f.write(json.dumps(result["record"]) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
