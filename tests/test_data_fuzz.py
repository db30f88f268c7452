"""Fuzz test of the CMA-Loc reader: a seeded mutation loop over the valid records (and image files) of a
tiny generated CMA-Loc folder.

Each mutation edits one or more records of one split file (wrong types, missing keys, NaN / Inf, huge
numbers, negative sizes, wrong / garbage RLE, wrong list lengths, strings where numbers go, nested junk,
misspelled keys, junk instead of a record, bad file names) and / or one image file the record names
(flipped bytes, garbage header, truncation, zero bytes, random bytes, another valid image of another
size, a PNG header announcing a huge image). Then the split is read as ``CMALocDataset`` with a random
style, image check, ``on_bad_record`` and ``unknown_fields``, and every sample is loaded.

What must hold, whatever the mutation:

* the only exception is gageo's own ``DataError`` (``DataValidationError`` included); a
  ``DataValidationError``'s problems each name the annotation file, a record index and a field, a
  load-time error names the annotation file, the record and the field, and a file-level error (the
  JSON cannot be read) names the annotation file;
* every sample yielded has finite tensors in range: images in [0, 1], masks in {0, 1}, the point
  prompt inside the S x S query, the box prompt within the official clamp (x, y in [0, S-1], w, h in
  [1, S]), the target box normalised in [0, 1] with positive size, the camera finite (and in [0, 1] in
  the ``eval`` style), the rotation a finite orthonormal matrix.

The default run makes 2500 mutations (about 20 s on one core); ``GAGEO_FUZZ_MUTATIONS`` sets another
count and ``GAGEO_FUZZ_SEED`` another seed (a failure prints the seed and mutation index that reproduce it).
"""

from __future__ import annotations

import copy
import json
import math
import os
import random
import shutil
import struct
import zlib
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from gageo.data.cmaloc import SPLIT_FILES, CMALocDataset
from gageo.data.transforms import DataError
from gageo.data.validation import DataValidationError
from helpers.datasets import rle_of, write_cmaloc_folder

MUTATIONS = int(os.environ.get("GAGEO_FUZZ_MUTATIONS", "2500"))
SEED = int(os.environ.get("GAGEO_FUZZ_SEED", "0"))
SIZE = 32  # model resolution S
SPLITS = ("train", "val")
FIELDS = (
    "city", "mono_filename", "sat_filename", "mono_point", "mono_bbox", "mono_segmentation", "sate_point",
    "sate_bbox", "sate_segmentation", "camera_position", "relative_yaw", "relative_pitch", "relative_roll",
    "rotation", "task_type", "size_category", "shape_category",
)
NUMERIC = ("mono_point", "mono_bbox", "sate_point", "sate_bbox", "camera_position", "relative_yaw",
           "relative_pitch", "relative_roll", "rotation")
HUGE = (1e308, -1e308, 1e39, -1e39, 3.4e38, 10**400, -(10**400), 2**63, 2**64 + 1, 1e20, -1e20, 2**31)
SPECIAL = (math.nan, math.inf, -math.inf)
STATS: Counter[str] = Counter()  # outcomes of the loop (its coverage is asserted)


# ---------------------------------------------------------------------- value generators
def junk(rng: random.Random, depth: int = 0) -> object:
    """A random JSON value, possibly nested."""
    kind = rng.randrange(10 if depth < 3 else 7)
    if kind == 0:
        return None
    if kind == 1:
        return rng.choice([True, False])
    if kind == 2:
        return rng.choice([0, -1, 1, 7, rng.randint(-10**6, 10**6)])
    if kind == 3:
        return rng.choice([0.5, -0.0, rng.uniform(-1e4, 1e4), *HUGE, *SPECIAL])
    if kind == 4:
        return rng.choice(["", "12", "nan", "drone_x.png", "\x00", "é✓", "0" * 300, "../../etc/passwd"])
    if kind == 5:
        return []
    if kind == 6:
        return {}
    if kind in (7, 8):
        return [junk(rng, depth + 1) for _ in range(rng.randrange(6))]
    return {rng.choice(["size", "counts", "x", "y", "a"]): junk(rng, depth + 1) for _ in range(rng.randrange(4))}


def garbage_counts(rng: random.Random) -> str | list:
    if rng.random() < 0.5:
        alphabet = "".join(chr(c) for c in range(48, 112)) + " \x00é~{|}"
        return "".join(rng.choice(alphabet) for _ in range(rng.randrange(0, 40)))
    return [rng.choice([0, 1, -1, 5, 2.5, 10**20, "3", None, True, rng.randint(0, 5000)]) for _ in range(rng.randrange(0, 8))]


def mutate_rle(rng: random.Random, rle: object) -> object:
    rle = copy.deepcopy(rle)
    if not isinstance(rle, dict):
        return junk(rng)
    choice = rng.randrange(9)
    if choice == 0:
        rle["counts"] = garbage_counts(rng)
    elif choice == 1 and isinstance(rle.get("counts"), str) and rle["counts"]:
        cut = rng.randrange(len(rle["counts"]))
        rle["counts"] = rle["counts"][:cut]  # truncated string
    elif choice == 2 and isinstance(rle.get("counts"), str) and rle["counts"]:
        chars = list(rle["counts"])
        chars[rng.randrange(len(chars))] = chr(rng.randrange(32, 127))
        rle["counts"] = "".join(chars)
    elif choice == 3:
        rle["size"] = rng.choice([[0, 0], [1, 1], [-5, 10], [10**9, 10**9], [2.5, 3], ["48", "48"], [48], [48, 48, 3],
                                  None, [math.nan, 1], [10**400, 1]])
    elif choice == 4:
        size = rle.get("size")
        if isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) for v in size):
            rle["size"] = [size[1], size[0]] if size[0] != size[1] else [size[0] + 1, size[1]]
    elif choice == 5:
        rle.pop(rng.choice(["size", "counts"]), None)
    elif choice == 6:
        size = rle.get("size")
        if isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and 0 < v < 5000 for v in size):
            mask = np.zeros(size, dtype=np.uint8)
            if rng.random() < 0.7:
                mask[rng.randrange(size[0]):, rng.randrange(size[1]):] = 1
            rle = rle_of(mask)  # a valid, different mask (possibly empty)
            if rng.random() < 0.5:  # uncompressed counts of the same mask (column-major runs, zeros first)
                flat = mask.T.flatten()
                runs, value, count = [], 0, 0
                for pixel in flat:
                    if pixel == value:
                        count += 1
                    else:
                        runs.append(count)
                        value, count = pixel, 1
                runs.append(count)
                rle = {"size": size, "counts": [int(r) for r in runs]}
    elif choice == 7:
        rle[rng.choice(["counts", "size"])] = junk(rng)
    else:
        rle["extra"] = junk(rng)
    return rle


def mutate_vector(rng: random.Random, value: object) -> object:
    value = copy.deepcopy(value)
    if not isinstance(value, list) or not value:
        return junk(rng)
    choice = rng.randrange(9)
    i = rng.randrange(len(value))
    if choice == 0:
        value[i] = rng.choice(SPECIAL)
    elif choice == 1:
        value[i] = rng.choice(HUGE)
    elif choice == 2:
        value[i] = rng.choice(["12", "", None, True, [1], {"x": 1}])
    elif choice == 3:
        value.append(rng.uniform(0, 10)) if rng.random() < 0.5 else value.pop()
    elif choice == 4 and isinstance(value[i], (int, float)) and not isinstance(value[i], bool):
        value[i] = -abs(value[i]) - rng.choice([0, 1, 100])  # negative sizes / coordinates
    elif choice == 5 and isinstance(value[i], (int, float)) and not isinstance(value[i], bool):
        value[i] = value[i] * rng.choice([0, 0.5, 2, 10, 1000, -1])
    elif choice == 6 and isinstance(value[i], (int, float)) and not isinstance(value[i], bool):
        value[i] = value[i] + rng.uniform(-60, 60)
    elif choice == 7 and len(value) == 2:
        return {"x": value[0], "y": rng.choice([value[1], "1", None])}
    else:
        value[i] = junk(rng)
    return value


def mutate_record(rng: random.Random, record: dict, names: dict[str, list[str]]) -> object:
    """One random edit of a (copy of a) record; may return junk instead of a record."""
    if rng.random() < 0.04:
        return junk(rng)
    record = dict(record)
    field = rng.choice(FIELDS)
    choice = rng.randrange(10)
    if choice == 0:
        record.pop(field, None)
    elif choice == 1:
        record[field] = junk(rng)
    elif choice == 2 and field in ("mono_segmentation", "sate_segmentation"):
        record[field] = mutate_rle(rng, record.get(field))
    elif choice in (2, 3) and field in NUMERIC:
        record[field] = mutate_vector(rng, record.get(field)) if isinstance(record.get(field), list) else rng.choice(
            [*SPECIAL, *HUGE, "45", None, [], rng.uniform(-1000, 1000)])
    elif choice == 4 and field in ("mono_filename", "sat_filename", "city"):
        pool = names["city" if field == "city" else ("mono" if field == "mono_filename" else "sat")]
        record[field] = rng.choice([*pool, "", ".", "..", "missing.png", "a/../" + rng.choice(pool), "x" * 300,
                                    "bad\x00name.png", 17])
    elif choice == 5 and field in record:  # a misspelled key: unknown field, the value moves away
        name = list(field)
        name.insert(rng.randrange(len(name) + 1), rng.choice(",_x"))
        record["".join(name)] = record.pop(field)
    elif choice == 6:
        record[field] = rng.choice([*SPECIAL, *HUGE])
    elif choice == 7 and field == "sate_bbox" and isinstance(record.get(field), list) and len(record[field]) == 4:
        box = list(record[field])
        box[rng.choice([2, 3])] = rng.choice([0.0, -1.0, -1e9, 1e-30, 1e9])
        record[field] = box
    elif choice == 8 and "sat_filename" in record:  # the alias the official eval code accepts
        record["sate_filename"] = record.pop("sat_filename")
    else:
        record[field] = mutate_vector(rng, record.get(field))
    return record


# ---------------------------------------------------------------------- image-file mutations
def _png_with_size(width: int, height: int) -> bytes:
    """A PNG whose (valid, CRC-correct) header announces ``width x height`` but holds a tiny image."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    pixels = zlib.compress(b"\x00" + b"\x80" * 3 * min(width, 64))
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", pixels) + chunk(b"IEND", b"")


def mutate_image_bytes(rng: random.Random, data: bytes, suffix: str) -> bytes:
    choice = rng.randrange(8)
    if choice == 0:  # flipped bytes in the middle
        buf = bytearray(data)
        for _ in range(rng.randrange(1, 40)):
            buf[rng.randrange(len(buf) // 4, len(buf))] = rng.randrange(256)
        return bytes(buf)
    if choice == 1:  # garbage header
        buf = bytearray(data)
        for k in range(rng.randrange(1, 24)):
            buf[k] = rng.randrange(256)
        return bytes(buf)
    if choice == 2:
        return data[: rng.randrange(len(data))]  # truncated
    if choice == 3:
        return b""
    if choice == 4:
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 2000)))
    if choice == 5:  # cut, with the end marker put back (passes a header check)
        tail = data[-12:] if suffix == ".png" else data[-2:]
        return data[: len(data) // 2] + tail
    if choice == 6:
        return _png_with_size(rng.choice([1, 20000, 70000, 2**31 - 1]), rng.choice([1, 20000, 70000]))
    # another valid image of another size (and maybe mode)
    from io import BytesIO

    width, height = rng.choice([(1, 1), (7, 5), (200, 30), (48, 48), (96, 96)])
    mode = rng.choice(["RGB", "L", "RGBA", "I;16"]) if suffix == ".png" else rng.choice(["RGB", "L"])
    image = Image.new(mode, (width, height), color=rng.randrange(256) if mode != "RGB" else (1, 2, 3))
    out = BytesIO()
    image.save(out, format="PNG" if suffix == ".png" else "JPEG")
    return out.getvalue()


# ---------------------------------------------------------------------- invariants
def check_sample(sample: dict, style: str) -> None:
    s = SIZE
    for key, value in sample.items():
        if isinstance(value, torch.Tensor) and value.is_floating_point():
            assert torch.isfinite(value).all(), f"{key} has non-finite values: {value}"
    for key in ("query_image", "reference_image"):
        image = sample[key]
        assert image.shape == (3, s, s) and image.dtype == torch.float32, key
        assert image.min() >= 0 and image.max() <= 1, key
    for key in ("prompt_mask", "target_mask"):
        mask = sample[key]
        assert mask.shape == (1, s, s), key
        assert ((mask == 0) | (mask == 1)).all(), key
    point = sample["prompt_point"]
    assert point.shape == (2,) and (point >= 0).all() and (point <= s).all(), f"prompt_point {point}"
    box = sample["prompt_box"]
    assert (box[:2] >= 0).all() and (box[:2] <= s - 1).all() and (box[2:] >= 1).all() and (box[2:] <= s).all(), box
    target = sample["target_box"]
    assert (target >= 0).all() and (target <= 1).all() and (target[2:] > 0).all(), f"target_box {target}"
    camera = sample["camera_position"]
    assert camera.shape == (2,)
    if style == "official_test":
        assert (camera >= 0).all() and (camera <= 1).all(), f"camera {camera}"
    else:
        assert camera.abs().max() < 1e4, f"camera {camera}"
    rotation = sample["rotation"].double()
    assert torch.allclose(rotation @ rotation.T, torch.eye(3, dtype=torch.float64), atol=1e-5), rotation
    assert sample["has_pose"].dtype == torch.bool and sample["has_rotation"].dtype == torch.bool


def check_error(err: Exception, json_file: Path, during: str) -> None:
    assert isinstance(err, DataError), f"{type(err).__name__} escaped {during}: {err}"
    message = str(err)
    if isinstance(err, DataValidationError):
        assert err.problems
        for problem in err.problems:
            assert problem.file == str(json_file) and isinstance(problem.index, int) and problem.field, problem
            assert f"{json_file}: record {problem.index}: field '{problem.field}'" in str(problem)
        return
    assert str(json_file) in message, f"the error does not name {json_file}: {message}"
    if during == "loading":
        assert ": record " in message and ": field '" in message, f"the error names no record / field: {message}"


# ---------------------------------------------------------------------- the loop
@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> dict[str, Path]:
    kwargs = dict(records_per_split={"train": 3, "val": 3}, crop_size=48, raw_size=96,
                  query_sizes=((48, 48), (64, 40)), camera_missing_every=3)
    return {
        ".png": write_cmaloc_folder(tmp_path_factory.mktemp("fuzz_png"), seed=11, **kwargs),
        ".jpg": write_cmaloc_folder(tmp_path_factory.mktemp("fuzz_jpg"), seed=12, image_format="jpg", **kwargs),
    }


def _run_one(rng: random.Random, folder: Path, originals: dict[str, list], names: dict[str, list[str]],
             suffix: str) -> str:
    """One mutation: edit, read everything, check, restore. Returns a short description (for failures)."""
    split = rng.choice(SPLITS)
    json_file = folder / "json" / SPLIT_FILES[split]
    records = copy.deepcopy(originals[split])
    target = rng.randrange(len(records))
    kind = rng.random()
    restore: list[tuple[Path, bytes]] = []
    text: str | None = None
    if kind < 0.03:
        text = rng.choice(["", "[", "{}", "null", "[1, 2", "\xff\xfe", json.dumps({"records": records})])
    elif kind < 0.05:
        records = rng.choice([[], records + records, [None], records[:1]])
    else:
        for _ in range(rng.choice([1, 1, 1, 2, 3])):
            index = rng.randrange(len(records)) if rng.random() < 0.2 else target
            if isinstance(records[index], dict):
                records[index] = mutate_record(rng, records[index], names)
        if rng.random() < 0.18:  # damage an image of the target record
            record = originals[split][target]
            folder_name = rng.choice(["mono", "sate" if split == "train" else "crop_sate"])
            name = record["mono_filename"] if folder_name == "mono" else record["sat_filename"]
            path = folder / "urban" / record["city"] / folder_name / name
            restore.append((path, path.read_bytes()))
            path.write_bytes(mutate_image_bytes(rng, restore[-1][1], suffix))
        if rng.random() < 0.05:  # clean records, only an image damaged, or nothing at all
            records = copy.deepcopy(originals[split])
    json_file.write_text(text if text is not None else json.dumps(records), encoding="utf-8", errors="surrogateescape")
    style = rng.choice(["official_test", "official_train"])
    options = dict(
        split=split, image_size=SIZE, style=style, image_check=rng.choice(["header", "decode", "none"]),
        image_check_cache=False, image_check_threads=1, on_bad_record=rng.choice(["raise", "skip"]),
        unknown_fields=rng.choice(["warn", "warn", "error"]), crop_size=rng.choice([None, 48]),
        raw_satellite_size=96, missing_camera=rng.choice([None, "default_centre", "unsupervised"]),
    )
    description = f"{suffix} {split} record {target}: {options}; records[{target}] = {str(records[target])[:400] if isinstance(records, list) and target < len(records) else records}"
    try:
        try:
            dataset = CMALocDataset(folder, **options)
        except Exception as err:  # noqa: BLE001 - the point of the test
            check_error(err, json_file, "construction")
            STATS["refused at set-up"] += 1
            return description
        STATS["datasets"] += 1
        STATS["records skipped"] += len({p.index for p in dataset.skipped})
        generator = torch.Generator().manual_seed(rng.randrange(2**31))
        for i in range(len(dataset)):
            try:
                if split == "train" and rng.random() < 0.3:
                    box = dataset.target_box(i, generator)
                    assert torch.isfinite(box).all() and (box >= 0).all() and (box <= 1).all(), box
                torch.manual_seed(rng.randrange(2**31))
                sample = dataset[i]
            except Exception as err:  # noqa: BLE001
                check_error(err, json_file, "loading")
                STATS["refused at load"] += 1
                continue
            check_sample(sample, style)
            STATS["samples"] += 1
    finally:
        for path, data in restore:
            path.write_bytes(data)
    return description


def test_fuzz_cmaloc_reader_raises_only_named_data_errors_and_yields_finite_in_range_samples(pristine, tmp_path):
    """MUTATIONS (default 2500) seeded mutations of records and images; see the module docstring."""
    torch.set_num_threads(1)
    STATS.clear()
    folders, originals, names = {}, {}, {}
    for suffix, source in pristine.items():
        folder = tmp_path / suffix.strip(".")
        shutil.copytree(source, folder)
        folders[suffix] = folder
        originals[suffix] = {s: json.loads((folder / "json" / SPLIT_FILES[s]).read_text()) for s in SPLITS}
        every = [r for s in SPLITS for r in originals[suffix][s]]
        names[suffix] = {"city": sorted({r["city"] for r in every}), "mono": [r["mono_filename"] for r in every],
                         "sat": [r["sat_filename"] for r in every]}
    for k in range(MUTATIONS):
        rng = random.Random(f"{SEED}:{k}")
        suffix = rng.choice(sorted(folders))
        try:
            _run_one(rng, folders[suffix], originals[suffix], names[suffix], suffix)
        except AssertionError as err:
            # rerun the same mutation to get its description (the rng is rebuilt from the seed and index)
            description = ""
            try:
                rng = random.Random(f"{SEED}:{k}")
                rng.choice(sorted(folders))
                description = _describe(rng, folders[suffix], originals[suffix], names[suffix], suffix)
            except Exception as again:  # noqa: BLE001
                description = f"(description failed: {again!r})"
            raise AssertionError(f"mutation {k} (GAGEO_FUZZ_SEED={SEED}): {err}\n  {description}") from err
    print(f"fuzz: {MUTATIONS} mutations (seed {SEED}): {dict(STATS)}")
    if MUTATIONS >= 500:  # the loop exercises every outcome, not only set-up refusals
        assert STATS["samples"] > MUTATIONS and STATS["refused at set-up"] > MUTATIONS // 5, dict(STATS)
        assert STATS["refused at load"] > 10 and STATS["records skipped"] > 10, dict(STATS)


def _describe(rng: random.Random, folder: Path, originals: dict, names: dict, suffix: str) -> str:
    try:
        return _run_one(rng, folder, originals, names, suffix)
    except AssertionError as err:
        return f"(reproduced: {err})"


def test_fuzz_mutators_produce_valid_json_and_cover_every_field():
    """The mutators themselves: every record field is hit and every mutated record still dumps to JSON."""
    rng = random.Random(SEED)
    record = {f: [1.0, 2.0] for f in FIELDS}
    hit = set()
    for _ in range(2000):
        mutated = mutate_record(rng, record, {"city": ["A"], "mono": ["m.png"], "sat": ["s.png"]})
        json.dumps(mutated)
        if isinstance(mutated, dict):
            hit |= {f for f in FIELDS if mutated.get(f) != record.get(f)}
    assert hit == set(FIELDS)
