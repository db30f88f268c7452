"""The text the demo page shows about an answer: the score / IoU / camera / angles / time fields of one
answer, the table of the three prompts, and a message cleared of the server's folders. Nothing here imports
Gradio."""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

from gageo.demo.session import Answer

__all__ = ["answer_fields", "three_table", "without_server_folders"]


def _fmt(value: float | None, digits: int = 3) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def answer_fields(answer: Answer | None, has_truth: bool) -> dict[str, str]:
    """The text fields of one answer (score, IoU, camera, angles, time)."""
    if answer is None:
        return dict.fromkeys(("score", "iou", "mask_iou", "camera", "angles", "time"), "")
    r = answer.result
    cam = r["camera_position"]
    camera = f"({cam[0]:.1f}, {cam[1]:.1f}) px"
    if r.get("camera_error_px") is not None:
        camera += f", {r['camera_error_px']:.1f} px from the truth"
    no_truth = "– (no ground truth for uploads)"
    return {
        "score": _fmt(r["score"]),
        "iou": _fmt(r.get("box_iou")) if has_truth else no_truth,
        "mask_iou": _fmt(r.get("mask_iou")) if has_truth else no_truth,
        "camera": camera,
        "angles": f"yaw {r['yaw_deg']:.1f}°, pitch {r['pitch_deg']:.1f}°, roll {r['roll_deg']:.1f}°",
        "time": f"{answer.seconds * 1000:.0f} ms ({answer.prompt_type} prompt; " + (
            "query and tile features reused from the encoder cache)" if answer.encoded_images == 0
            else f"{answer.encoded_images} image(s) through the encoder)"),
    }


def three_table(answers: Sequence[Answer], seconds: float, encoded: int, missing: Sequence[str],
                has_truth: bool) -> str:
    rows = ["| prompt | score | box IoU | mask IoU | camera px | time |", "|---|---:|---:|---:|---|---:|"]
    for a in answers:
        r = a.result
        rows.append(f"| {a.prompt_type} | {_fmt(a.score)} | {_fmt(r.get('box_iou')) if has_truth else '–'} | "
                    f"{_fmt(r.get('mask_iou')) if has_truth else '–'} | ({r['camera_position'][0]:.0f}, "
                    f"{r['camera_position'][1]:.0f}) | {a.seconds * 1000:.0f} ms |")
    note = (f"\n\n{len(answers)} prompt(s) in {seconds * 1000:.0f} ms; the encoder ran on {encoded} image(s) "
            f"in all: the query and tile features are computed once and reused by every prompt.")
    if missing:
        note += f" Not run (no prompt): {', '.join(missing)}."
    return "\n".join(rows) + note


def without_server_folders(text: str, folders: Sequence[Path]) -> str:
    """``text`` with every path inside one of ``folders`` (Gradio's uploads, the sessions' files) cut to its file
    name: the page names the file a visitor chose, never the server's temporary copy of it."""
    for folder in folders:
        for prefix in dict.fromkeys((str(folder), str(Path(folder).resolve()))):
            text = re.sub(re.escape(prefix.rstrip("/\\")) + r"[/\\](?:[^/\\\s'\"`]+[/\\])*", "", text)
    return text
