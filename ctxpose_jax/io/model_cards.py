"""Model cards of released directories (``MODEL_CARD.md``): the sections of Hugging Face's model
cards, each holding what the release can say from its files (networks, objects, training
configuration, held-out results) followed by the releaser's own text for that section from a
notes file (:func:`notes_sections`): intended use, operating range, evaluation on data the
workdir does not hold, limitations, licences of the data."""

from __future__ import annotations

import datetime
import json
import pathlib

__all__ = ["CARD_SECTIONS", "notes_sections", "pose_model_card", "segmenter_card", "read_json"]

#: every card's sections, in order; a notes file's ``## X`` lands under the section ``X``
CARD_SECTIONS = (
    "Model details",
    "Intended use",
    "Out-of-scope use",
    "Objects",
    "Inputs and outputs",
    "Operating range",
    "Training data",
    "Evaluation",
    "Limitations",
    "Use",
    "Licences",
    "Citation",
)

_CITATION = [
    "Cite the method these networks implement and the one it builds on:",
    "",
    "```bibtex",
    "@misc{kumar_contextaware,",
    "  title  = {Context-aware 6D Pose Estimation of Known Objects using RGB-D data},",
    "  author = {Kumar, Ankit and Shukla, Priya and Kushwaha, Vandana and Nandi, G. C.},",
    "  note   = {Center of Intelligent Robotics, Indian Institute of Information Technology Allahabad}",
    "}",
    "@inproceedings{wang2019densefusion,",
    "  title     = {DenseFusion: 6D Object Pose Estimation by Iterative Dense Fusion},",
    "  author    = {Wang, Chen and Xu, Danfei and Zhu, Yuke and Mart{\\'\\i}n-Mart{\\'\\i}n, Roberto and Lu, Cewu and "
    "Fei-Fei, Li and Savarese, Silvio},",
    "  booktitle = {CVPR},",
    "  year      = {2019}",
    "}",
    "```",
]


def read_json(path: pathlib.Path):
    """The JSON at ``path``, or None where there is no such file."""
    return json.loads(path.read_text()) if path.is_file() else None


def _percent(x) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def notes_sections(text: str | None, where="notes") -> dict[str, list[str]]:
    """The releaser's text per card section: ``## Section`` headings of :data:`CARD_SECTIONS`
    (text before the first heading belongs to "Limitations"). An unknown heading raises
    ``ValueError`` naming ``where``, so no text is left out of the card unseen."""
    sections: dict[str, list[str]] = {}
    current = "Limitations"
    for line in (text or "").splitlines():
        if line.startswith("## "):
            current = line[3:].strip()
            if current not in CARD_SECTIONS:
                raise ValueError(
                    f"{where}: unknown card section '## {current}'; the sections are {list(CARD_SECTIONS)}"
                )
            continue
        sections.setdefault(current, []).append(line)
    return {k: "\n".join(v).strip().splitlines() for k, v in sections.items() if "\n".join(v).strip()}


def _assemble(title: str, intro: str, generated: dict, notes: dict) -> str:
    lines = [f"# {title}", "", intro, ""]
    for section in CARD_SECTIONS:
        body = list(generated.get(section, []))
        if section in notes:
            body += ([""] if body else []) + notes[section]
        lines += [f"## {section}", "", *(body or ["Not stated by the releaser."]), ""]
    return "\n".join(lines)


def _release_line(command: str) -> str:
    from ctxpose_jax import __version__

    return f"Released {datetime.date.today().isoformat()} by `{command}` (ctxpose-jax {__version__})."


def _licence_lines(seg_config, data_line: str) -> list:
    lines = ["The code and these parameters: MIT (the ctxpose-jax licence)."]
    if seg_config is not None and seg_config.backbone != "none":
        from ctxpose_jax.models import backbones

        lines.append(
            f"The frozen {seg_config.backbone} backbone's weights are read at load time from its PyPI package "
            f"({backbones.backbone(seg_config.backbone).weights}) and are not stored here."
        )
    return lines + [data_line]


def _object_lines(metadata) -> list:
    symmetric, names = set(metadata.symmetric_ids), dict(metadata.object_names)
    lines = []
    for o in metadata.object_ids:
        d = metadata.diameters.get(o)
        kind = "symmetric" if o in symmetric else "non-symmetric"
        name = f" ({names[o]})" if o in names else ""
        lines.append(f"- object {o}{name}: {kind}" + ("" if d is None else f", diameter {1000 * d:.1f} mm"))
    return lines + ["", "Object ids are those of the training data's models (`models_info.json`)."]


def _operating_lines(metadata, train_config) -> list:
    data = train_config.get("data", {})
    scene = data.get("scene", {})
    distance = scene.get("camera_distance", data.get("synth_camera_distance"))
    elevation = scene.get("camera_elevation", data.get("synth_camera_elevation"))
    lines = []
    if distance and elevation:
        lines.append(
            f"Training views: cameras {distance[0]:g}-{distance[1]:g} m from the scene's centre, "
            f"{elevation[0]:g}-{elevation[1]:g} degrees above the table."
        )
    if metadata is not None and metadata.crop_size:
        lines.append(
            f"Each object is seen through a {metadata.crop_size} x {metadata.crop_size} colour crop and "
            f"{metadata.num_points} depth points of its mask; an object with fewer valid depth points is reported lost."
        )
    return lines


def _segmenter_line(frames: str, result: dict, scores) -> str:
    """``Segmenter, N FRAMES: mean IoU ..., detection rate ...`` of a segmentation result."""
    names = {"iou": "mean IoU", "precision": "precision", "recall": "recall", "detection_rate": "detection rate"}
    count = f"{result['frames']} " if "frames" in result else ""
    values = [f"{names[s]} {_percent(result['mean'].get(s))}" for s in (*scores, "detection_rate")]
    return f"Segmenter, {count}{frames}: {', '.join(values)}."


def pose_model_card(name, workdir, location, config, seg_config, sizes, rounding, storage_dtype, real_segmentation,
                    notes, metadata=None, where="notes") -> str:  # fmt: skip
    """The card of a pose-model release (:func:`ctxpose_jax.io.release.release`): ``workdir``
    its training workdir (``config.json``, ``results.json``, the segmenter's), ``location`` the
    release directory as the user named it, ``notes`` the releaser's Markdown (``where``: its
    file, for errors)."""
    workdir = pathlib.Path(workdir)
    results = read_json(workdir / "results.json")
    seg_results = read_json(workdir / "segmenter_results.json")
    train_config = read_json(workdir / "config.json") or {}
    details = [
        _release_line("ctxpose-release"),
        "",
        f"- Pose model: mode `{config.mode}`, colour encoder `{config.encoder}`, {config.num_objects} objects, "
        f"{sizes['model_params']:,} parameters ({sizes['model_bytes'] / 1e6:.1f} MB on disk).",
    ]
    if seg_config is not None:
        if seg_config.backbone == "none":
            network = f"widths {tuple(seg_config.widths)}, normalisation {seg_config.norm}, stem {seg_config.stem}"
        else:
            network = (
                f"ImageNet-pretrained {seg_config.backbone} backbone (read from its package when loaded; only the "
                f"layers training changed are stored), decoder width {seg_config.decoder_width}"
            )
        details.append(
            f"- Segmenter: {network}, image scale {seg_config.scale}, "
            f"{sizes['segmenter_params']:,} parameters ({sizes['segmenter_bytes'] / 1e6:.1f} MB on disk)."
        )
    details.append(
        f"- Parameters stored in {storage_dtype} (float32 once loaded): the largest change to a parameter "
        f"is {rounding['max_abs']:.2e} ({rounding['max_rel']:.2e} of that parameter's largest magnitude). "
        "The accuracy below was measured with the float32 parameters."
    )
    data, optim = train_config.get("data", {}), train_config.get("optim", {})
    appearance = data.get("scene", {}).get("appearance", data.get("synth_appearance", "-"))
    if train_config:
        training = [
            f"Data `{data.get('kind', '?')}` at `{data.get('root', '?')}` (appearance `{appearance}`), "
            f"{optim.get('steps', '?')} steps of {optim.get('batch_size', '?')}, seed {train_config.get('seed', '?')}; "
            "the full configuration is `training_config.json` beside this card."
        ]
    else:
        training = ["The workdir has no `config.json`; the training settings are unknown."]
    seg_train = read_json(workdir / "segmenter_config.json")
    if seg_train:
        seg_data, seg = seg_train.get("data", {}), seg_train.get("segmenter", {})
        training += [
            "",
            f"Segmenter: data `{seg_data.get('kind', '?')}` at `{seg_data.get('root', '?')}`, {seg.get('steps', '?')} "
            f"steps of {seg.get('batch_size', '?')}; the full configuration is `segmenter_training_config.json`.",
        ]
    evaluation = []
    if results:
        evaluation += [
            "Pose, held-out split of the training data, ADD(-S) < 0.1 d (mean over objects):",
            "",
            "| stage | all | symmetric | non-symmetric |",
            "|---|---:|---:|---:|",
        ]
        by_type = results.get("mean_by_type", {})
        for stage in results.get("stages", sorted(results.get("mean", {}))):
            kinds = [_percent(by_type.get(kind, {}).get(stage)) for kind in ("symmetric", "nonsymmetric")]
            evaluation.append(f"| {stage} | {_percent(results['mean'].get(stage))} | {kinds[0]} | {kinds[1]} |")
        evaluation.append("")
    if seg_results:
        evaluation.append(_segmenter_line("held-out synthetic frames", seg_results, ("iou", "precision", "recall")))
    if real_segmentation:
        frames = f"real frames (`{real_segmentation.get('split', '?')}`)"
        evaluation.append(_segmenter_line(frames, real_segmentation, ("iou",)))
    generated = {
        "Model details": details,
        "Intended use": [
            "Poses (`R`, `t`) of the objects under Objects in RGB-D frames like its training data's (Operating "
            "range), at most one instance of each object a frame (masks are keyed by object id). With model points "
            "(this directory carries them) each pose is verified against the depth and carries a fit score in [0, 1] "
            "to threshold."
        ],
        "Out-of-scope use": [
            "Objects not listed below; several instances of one object in a frame; frames far outside the operating "
            "range; acting on a pose without thresholding its score on frames of one's own setting."
        ],
        "Objects": _object_lines(metadata) if metadata is not None and metadata.object_ids else [],
        "Inputs and outputs": [
            "An RGB image (uint8), a depth image (metres inside; a 16-bit PNG is scaled by `depth_scale` mm per unit) "
            "and the camera matrix (OpenCV pinhole); optionally a visible mask per object instead of the segmenter. "
            "Outputs per object: `R`, `t` (metres, `x_cam = R x_model + t`), the fit score `score` and the network's "
            "`confidence`, or the reason the object was lost."
        ],
        "Operating range": _operating_lines(metadata, train_config),
        "Training data": training,
        "Evaluation": evaluation,
        "Use": [
            "```bash",
            f"ctxpose-predict --checkpoint {location} --rgb RGB.png --depth DEPTH.png --camera CAMERA.json --out OUT",
            f"ctxpose-predict --checkpoint {location} --scene BOP_SCENE_OR_SPLIT --out OUT   # every image, one CSV",
            f"ctxpose-evaluate --checkpoint {location} --dataset BOP_ROOT --masks predicted",
            "```",
            "",
            "Conventions: metres, `x_cam = R x_model + t`, OpenCV pinhole cameras, object ids of the training data.",
        ],
        "Licences": _licence_lines(
            seg_config, "The object models and any real data keep the licences of their datasets."
        ),
        "Citation": _CITATION,
    }
    return _assemble(name, f"A pose-estimation release of ctxpose-jax for {config.num_objects} objects.", generated,
                     notes_sections(notes, where))  # fmt: skip


def _real_frames_lines(real_frames) -> list:
    """Which labelled real frames a segmenter was trained on and which it was scored on."""
    if not real_frames:
        return ["Trained on renders only: no real frames."]

    def names(frames):
        by_split = {}
        for split, scene, image in frames:
            by_split.setdefault(f"{split}/{int(scene):06d}", []).append(str(image))
        return "; ".join(f"`{k}` images {', '.join(v)}" for k, v in by_split.items()) or "none"

    return [
        f"Labelled real frames of `{real_frames.get('root', '?')}` in {_percent(real_frames.get('share'))} of "
        f"each batch, {len(real_frames.get('train', []))} frames: {names(real_frames.get('train', []))}.",
        "",
        f"Held out (never trained on): {names(real_frames.get('test', []))}.",
    ]


def _segmentation_row(what, result) -> str:
    m, ap = result["mean"], result.get("mask_ap") or {}
    ap_text = "-" if not ap else f"{100 * ap['ap']:.1f} (AP50 {100 * ap['ap50']:.1f})"
    return (
        f"| {what} | {result.get('frames', '?')} | {_percent(m.get('iou'))} | {_percent(m.get('detection_rate'))} "
        f"| {ap_text} |"
    )


def segmenter_card(name, location, seg_config, object_ids, sizes, rounding, storage_dtype, seg_results, seg_train,
                   other, notes, where="notes") -> str:  # fmt: skip
    """The card of a segmenter-only release (:func:`ctxpose_jax.io.release.release_segmenter`)."""
    seg = (seg_train or {}).get("segmenter", {})
    data = (seg_train or {}).get("data", {})
    network = (
        f"- ImageNet-pretrained {seg_config.backbone} backbone, read from its package when loaded (only the layers "
        f"training changed are stored), decoder width {seg_config.decoder_width}, image scale {seg_config.scale}."
        if seg_config.backbone != "none"
        else f"- Trained from scratch: widths {tuple(seg_config.widths)}, image scale {seg_config.scale}."
    )
    evaluation = [
        "Means over the objects; detection: instances at least 10 % visible whose mask the predicted one overlaps "
        "with IoU >= 0.5; mask AP: COCO's, IoU 0.5:0.95.",
        "",
        "| frames | count | IoU | detection | mask AP |",
        "|---|---:|---:|---:|---:|",
    ]
    if seg_results:
        evaluation.append(_segmentation_row("held-out renders", seg_results))
        if seg_results.get("real"):
            evaluation.append(_segmentation_row("held-out labelled real frames (Training data)", seg_results["real"]))
    evaluation += [_segmentation_row(label, result) for label, result in other]
    generated = {
        "Model details": [
            _release_line("ctxpose-release --segmenter-only"),
            "",
            network,
            f"- {sizes['segmenter_params']:,} parameters stored ({sizes['segmenter_bytes'] / 1e6:.1f} MB on disk) in "
            f"{storage_dtype}, float32 once loaded: the largest change to a parameter is {rounding['max_abs']:.2e} "
            f"({rounding['max_rel']:.2e} of that parameter's largest magnitude). The scores below were measured with "
            "the float32 parameters.",
        ],
        "Intended use": [
            "The masks of the objects below in colour images of the scene it was trained on, for the pose networks of "
            "a model directory of the same objects (at most one instance of each object a frame)."
        ],
        "Out-of-scope use": ["Other objects; other scenes than the one of its labelled frames (Training data)."],
        "Objects": [f"Object ids {list(object_ids)} (the training data's; class k + 1 is the k-th)."],
        "Inputs and outputs": [
            "An RGB image (uint8). Output: a label per pixel (0 background, k + 1 the k-th object), and per object "
            "its most confident connected region as its mask."
        ],
        "Training data": [
            f"{seg.get('steps', '?')} steps of {seg.get('batch_size', '?')} frames: renders `{data.get('kind', '?')}` "
            f"at `{data.get('root', '?')}`, and:",
            "",
            *_real_frames_lines((seg_results or {}).get("real_frames")),
            "",
            "The full configuration is `segmenter_training_config.json` beside this card.",
        ],
        "Evaluation": evaluation,
        "Use": [
            "```bash",
            f"ctxpose-predict --checkpoint POSE_MODEL_DIR --segmenter {location} --rgb RGB.png --depth DEPTH.png "
            "--camera CAMERA.json --out OUT",
            f"ctxpose-evaluate --segmentation --checkpoint {location} --dataset BOP_ROOT --split SPLIT",
            "```",
            "",
            f'In Python: `Predictor.load(POSE_MODEL_DIR, segmenter="{location}")`.',
        ],
        "Licences": _licence_lines(seg_config, "The real frames it was trained on keep the licence of their dataset."),
        "Citation": _CITATION,
    }
    intro = "A segmenter alone, used with the pose networks of a model directory of the same objects."
    return _assemble(name, intro, generated, notes_sections(notes, where))
