"""Saving and loading classifiers with their metadata sidecar.

A model ``m.keras`` travels with ``m.keras.json``: classes in output order,
input size, preprocessing, recipe, seed, data fingerprint and split, history,
library versions and the sha256 of the model file. ``.keras`` files load in
Keras' safe mode (no Python code inside a model runs unless ``unsafe=True``);
legacy ``.h5`` files (the seed paper's format) load too.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from audit.core.errors import ModelError
from audit.core.files import atomic_write_text
from audit.core.provenance import sha256_file
from model.preprocess import check_mode

METADATA_VERSION = 1
MODEL_SUFFIXES = (".keras", ".h5", ".hdf5", ".tflite", ".onnx")
_UNSAFE_HINT = "inspect the file; if you trust it, pass --unsafe to allow the Python code in it"


@dataclass
class Classifier:
    """A loaded model and what is known about it.

    Attributes
    ----------
    model : keras.Model or None
        Takes raw RGB pixels in [0, 255] after ``preprocessing``; None for a
        TFLite flatbuffer or an ONNX graph, which :mod:`model.engines` runs directly.
    classes : list of str
        Class of each output column.
    image_size : int
        Square input side, pixels.
    preprocessing : {"mobilenet", "unit", "raw"}
    path, sha256 : str
    meta : dict
        The sidecar's content (``{}`` when there is none).
    assumptions : list of str
        What had to be assumed because the sidecar was missing.
    graph : model.onnx_graph.Graph or None
        An ONNX model's checked graph, which the ONNX Runtime engine runs.
    """

    model: object
    classes: list[str]
    image_size: int
    preprocessing: str
    path: str
    sha256: str
    meta: dict
    assumptions: list[str]
    graph: object = None

    def forward(self):
        """The compiled forward pass (raw pixels -> probabilities)."""
        from model.predict import compiled_forward

        return compiled_forward(self.model, self.preprocessing)


def metadata_path(model_path: str | os.PathLike) -> Path:
    """Where the sidecar of ``model_path`` lives: ``<model file>.json``."""
    return Path(str(model_path) + ".json")


def save_classifier(model, meta: dict, path: str | os.PathLike) -> dict:
    """Write ``model`` and its sidecar atomically; return the sidecar written.

    ``meta`` must hold ``classes``, ``image_size`` and ``preprocessing``;
    ``format_version``, ``model_file`` and ``model_sha256`` are added here.
    """
    path = Path(path)
    if path.suffix not in (".keras", ".h5"):
        raise ModelError(
            f"{path}: model files must end in .keras (or .h5 for the legacy format)",
            "choose an --out name like model.keras",
        )
    from audit.core.files import OutputError

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix)
        os.close(fd)
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {exc.strerror or exc}",
                          "choose a writable --out") from None
    try:
        model.save(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise OutputError(f"cannot write {path}: {exc.strerror or exc}",
                          "choose a writable --out") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    full = {
        "format_version": METADATA_VERSION,
        **meta,
        "model_file": path.name,
        "model_sha256": sha256_file(path),
    }
    atomic_write_text(metadata_path(path), json.dumps(full, indent=2))
    return full


def read_metadata(path: Path) -> dict:
    side = metadata_path(path)
    if not side.exists():
        return {}
    try:
        meta = json.loads(side.read_text(encoding="utf-8"))
    except (RecursionError, OSError, ValueError) as exc:
        raise ModelError(f"{side}: unreadable metadata ({exc})", "delete or restore it") from None
    if not isinstance(meta, dict) or meta.get("format_version") != METADATA_VERSION:
        version = meta.get("format_version") if isinstance(meta, dict) else None
        raise ModelError(
            f"{side}: metadata format_version {version!r} is not {METADATA_VERSION}",
            "re-save the model with this version of waste-audit",
        )
    _check_meta(meta, side)
    return meta


def _load_keras(path: Path, unsafe: bool):
    import keras

    if path.suffix == ".keras":
        import zipfile

        if not zipfile.is_zipfile(path):
            raise ModelError(f"{path}: not a loadable Keras model (not a .keras zip archive)",
                             "check the file was saved by Keras 3 with model.save()")
    try:
        if path.suffix == ".keras":
            return keras.saving.load_model(path, compile=False, safe_mode=not unsafe)
        if not unsafe:
            _refuse_unsafe_h5(path)
        return keras.models.load_model(path, compile=False, safe_mode=not unsafe)
    except ModelError:
        raise
    except ValueError as exc:
        text = str(exc)
        if "safe_mode" in text or "Lambda" in text or "unsafe" in text.lower():
            raise ModelError(
                f"{path}: refused to load, the model holds Python code (a Lambda layer)",
                _UNSAFE_HINT,
            ) from None
        raise ModelError(f"{path}: not a loadable Keras model ({text.splitlines()[0]})",
                         "check the file was saved by Keras 3 or as legacy .h5") from None
    except Exception as exc:  # zip/h5 libraries raise many unrelated types on junk input
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ModelError(f"{path}: not a loadable Keras model ({first})",
                         "check the file was saved by Keras 3 or as legacy .h5") from None


def _refuse_unsafe_h5(path: Path) -> None:
    """Legacy .h5 files store Lambda layers as Python bytecode; look before loading."""
    import h5py

    try:
        with h5py.File(path, "r") as fh:
            config = fh.attrs.get("model_config")
    except OSError as exc:
        raise ModelError(f"{path}: not an HDF5 model file ({exc})",
                         "check the path, or re-save the model") from None
    if config is None:
        raise ModelError(f"{path}: HDF5 file holds no model (weights only?)",
                         "save the whole model with model.save()")
    if isinstance(config, bytes):
        config = config.decode("utf-8")
    if '"class_name": "Lambda"' in config:
        raise ModelError(
            f"{path}: refused to load, the model holds Python code (a Lambda layer)",
            _UNSAFE_HINT,
        )


def _load_tflite(path: Path, meta: dict, digest: str) -> Classifier:
    """A TFLite/LiteRT flatbuffer with its sidecar (from ``audit export``): run, not built.

    The flatbuffer is opened once here so a corrupt file is a ModelError now, not
    a crash in the middle of the audit.
    """
    if not meta:
        raise ModelError(f"{path}: a .tflite model needs its sidecar {metadata_path(path).name} "
                         "(classes, image size, preprocessing)",
                         "export it with `audit export MODEL --tflite OUT`, which writes one")
    from model.engines import interpreter

    try:
        interp = interpreter(path.read_bytes(), 1)
        interp.allocate_tensors()
        shape = tuple(int(v) for v in interp.get_input_details()[0]["shape"])
        n_out = int(interp.get_output_details()[0]["shape"][-1])
    except (ValueError, RuntimeError, OSError, IndexError) as exc:
        raise ModelError(f"{path}: not a loadable TFLite flatbuffer "
                         f"({str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__})",
                         "re-export it with `audit export`") from None
    size = meta["image_size"]
    if len(shape) != 4 or shape[1:] != (size, size, 3):
        raise ModelError(f"{path}: input shape {shape} does not match the sidecar's image size "
                         f"{size}", "re-export the model with `audit export`")
    if n_out != len(meta["classes"]):
        raise ModelError(f"{path}: flatbuffer has {n_out} outputs but the sidecar lists "
                         f"{len(meta['classes'])} classes", "re-export the model")
    return Classifier(model=None, classes=list(meta["classes"]), image_size=size,
                      preprocessing=check_mode(meta["preprocessing"]), path=str(path),
                      sha256=digest, meta=meta, assumptions=[])


def _load_onnx(path: Path, meta: dict, digest: str, preprocessing: str | None) -> Classifier:
    """An ONNX graph with its sidecar, checked against it (:func:`model.onnx_graph.check_graph`)
    and run once on a blank image, so a graph that cannot be audited is a ModelError now.
    The checked graph is kept in ``Classifier.graph`` for the engine."""
    side = metadata_path(path)
    if not meta:
        raise ModelError(f"{path}: an ONNX model needs its sidecar {side.name} (classes, "
                         "image size, preprocessing, and an 'onnx' table: layout, mean, std, "
                         "output)", "write one by hand (README, 'Bring your own model') or "
                         "export with `audit export MODEL --onnx OUT`")
    from model.onnx_graph import check_graph

    graph = check_graph(path, meta, side)
    assumptions = [] if meta.get("model_sha256") else [
        f"the sidecar {side.name} does not pin the model's sha256 (model_sha256); "
        "a replaced model file would not be noticed"]
    return Classifier(model=None, classes=list(meta["classes"]), image_size=meta["image_size"],
                      preprocessing=check_mode(preprocessing or meta["preprocessing"]),
                      path=str(path), sha256=digest, meta={**meta, "format": "onnx"},
                      assumptions=assumptions, graph=graph)


def fetch_model(path: str | os.PathLike) -> Path:
    """A local path for ``path``: itself, or for a URI (``gs://``, ``s3://``, ...) a copy
    of the model file and its sidecar fetched through fsspec into the cache folder (a
    Beam worker on another machine reaches the model this way)."""
    from model.items import is_uri

    text = str(path)
    if not is_uri(text):
        return Path(text[len("file://"):] if text.startswith("file://") else text)
    import hashlib

    from audit.core.files import atomic_write_bytes
    from model.engines import cache_dir

    try:
        import fsspec
    except ImportError:
        raise ModelError(f"model {text} is a URI, and fsspec is not installed",
                         "pip install fsspec (and its filesystem, e.g. gcsfs)") from None
    name = text.rstrip("/").rsplit("/", 1)[-1]
    local = cache_dir().parent / "models" / hashlib.sha256(text.encode()).hexdigest()[:16] / name
    for src, dst in ((text, local), (text + ".json", Path(str(local) + ".json"))):
        try:
            with fsspec.open(src, "rb") as fh:
                data = fh.read()
        except FileNotFoundError:
            if src == text:
                raise ModelError(f"model file {text} does not exist",
                                 "pass the right --model URI") from None
            continue  # no sidecar: the model is loaded with assumptions, as a local one
        except (OSError, ValueError) as exc:
            raise ModelError(f"model {src} cannot be read ({str(exc)[:120]})",
                             "check the URI and its credentials") from None
        atomic_write_bytes(dst, data)
    return local


_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def check_model_file(path: str | os.PathLike) -> Path:
    """A model path that exists, is readable, has a known suffix and holds what that suffix
    promises (a Keras zip with its config, an HDF5 file, a TFLite flatbuffer): all read
    from the file's first and last bytes, with no TensorFlow, so a text file named
    ``.keras`` is refused in milliseconds."""
    path = fetch_model(path)
    if path.is_dir():
        raise ModelError(f"--model {path} is a folder, not a model file",
                         "pass the model file itself (.keras, .h5, .tflite or .onnx)")
    if not path.is_file():
        raise ModelError(f"model file {path} does not exist",
                         "train one with `audit train` or pass the right --model path")
    if path.suffix not in MODEL_SUFFIXES:
        raise ModelError(f"{path}: unknown model format {path.suffix or '(none)'}",
                         f"expected one of {', '.join(MODEL_SUFFIXES)}")
    if not os.access(path, os.R_OK):
        raise ModelError(f"model file {path} is not readable (permission denied)",
                         "check its permissions")
    _check_format(path)
    return path


def _check_format(path: Path) -> None:
    """The file's content matches its suffix (ModelError naming what it is instead)."""
    import zipfile

    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
    except OSError as exc:
        raise ModelError(f"model file {path} cannot be read ({exc.strerror})",
                         "check the path and its permissions") from None
    if path.suffix == ".keras":
        why = None
        try:
            with zipfile.ZipFile(path) as zf:
                if "config.json" not in zf.namelist():
                    why = "a zip archive without the config.json a Keras 3 model holds"
        except (zipfile.BadZipFile, OSError, ValueError, EOFError):
            why = ("an empty file" if not head else "truncated or not a zip archive"
                   if head.startswith(b"PK") else "not a zip archive")
        if why:
            raise ModelError(f"{path}: not a loadable Keras model ({why})",
                             "pass a model saved by Keras 3 with model.save('m.keras'), "
                             "or re-save it")
    elif path.suffix in (".h5", ".hdf5") and head != _HDF5_SIGNATURE:
        raise ModelError(f"{path}: not an HDF5 model file (no HDF5 signature)",
                         "pass a legacy model saved with model.save('m.h5')")
    elif path.suffix == ".tflite":
        with open(path, "rb") as fh:
            first = fh.read(8)
        if len(first) < 8 or first[4:8] != b"TFL3":
            raise ModelError(f"{path}: not a loadable TFLite flatbuffer (no TFL3 identifier)",
                             "export it with `audit export MODEL --tflite OUT`")


def peek_classes(path: str | os.PathLike) -> list[str] | None:
    """The model's classes from its sidecar, checked against the file's sha256, without
    TensorFlow; None when there is no sidecar (the data's classes are assumed)."""
    path = check_model_file(path)
    meta = read_metadata(path)
    if not meta:
        return None
    if _stale(meta, path, sha256_file(path)):
        raise ModelError(
            f"{path}: file does not match its metadata {metadata_path(path).name} "
            "(sha256 differs; the model was replaced after training)",
            "delete the stale .json sidecar or restore the original model file")
    return list(meta["classes"])


def _stale(meta: dict, path: Path, digest: str) -> bool:
    """The sidecar pins another file. A hand-written ONNX sidecar may leave
    ``model_sha256`` out (recorded as an assumption); every other one must pin it."""
    if path.suffix == ".onnx" and "model_sha256" not in meta:
        return False
    return meta.get("model_sha256") != digest


def _check_meta(meta: dict, side: Path) -> None:
    """The sidecar fields the audit relies on, with their types."""
    classes = meta.get("classes")
    size = meta.get("image_size")
    if not (isinstance(classes, list) and len(classes) >= 2
            and all(isinstance(c, str) and c for c in classes)
            and len(set(classes)) == len(classes)):
        raise ModelError(f"{side}: 'classes' must list at least 2 distinct class names. "
                         f"Received `classes={str(classes)[:80]}`", "restore the sidecar")
    if isinstance(size, bool) or not isinstance(size, int) or not 8 <= size <= 4096:
        raise ModelError(f"{side}: 'image_size' must be an integer in 8..4096. "
                         f"Received `image_size={size!r}`", "restore the sidecar")
    if not isinstance(meta.get("preprocessing"), str):
        raise ModelError(f"{side}: 'preprocessing' is missing", "restore the sidecar")
    if meta.get("data") is not None and not isinstance(meta["data"], dict):
        raise ModelError(f"{side}: 'data' must be a table", "restore the sidecar")


def load_classifier(
    path: str | os.PathLike,
    *,
    unsafe: bool = False,
    classes: list[str] | None = None,
    preprocessing: str | None = None,
) -> Classifier:
    """Load a model file and its sidecar, validating before building anything.

    Parameters
    ----------
    path : path to a .keras or .h5 file
    unsafe : bool, default=False
        Allow models holding Python code (Lambda layers).
    classes : list of str, optional
        Class order to assume when the model has no sidecar.
    preprocessing : {"mobilenet", "unit", "raw"}, optional
        Overrides the sidecar; for a model without one it defaults to "unit"
        (the seed paper's scaling), recorded in ``assumptions``.

    Raises
    ------
    ModelError
        Missing, unsafe or broken file; a sidecar that does not match it.
    """
    path = check_model_file(path)
    meta = read_metadata(path)
    digest = sha256_file(path)
    if meta and _stale(meta, path, digest):
        raise ModelError(
            f"{path}: file does not match its metadata {metadata_path(path).name} "
            "(sha256 differs; the model was replaced after training)",
            "delete the stale .json sidecar or restore the original model file",
        )
    if path.suffix == ".tflite":
        return _load_tflite(path, meta, digest)
    if path.suffix == ".onnx":
        return _load_onnx(path, meta, digest, preprocessing)
    model = _load_keras(path, unsafe)
    assumptions: list[str] = []
    shape = model.input_shape
    if not isinstance(shape, tuple) or len(shape) != 4 or shape[1] != shape[2] \
            or shape[3] != 3:
        raise ModelError(f"{path}: input shape {shape} is not (None, s, s, 3)",
                         "waste-audit audits square RGB image classifiers")
    if shape[1] is None:
        if not meta:
            raise ModelError(f"{path}: input shape {shape} has no fixed image size and no "
                             "sidecar gives one",
                             "save the model with a fixed input size, or add a sidecar "
                             "with image_size")
        shape = (None, meta["image_size"], meta["image_size"], 3)
    out_shape = model.output_shape
    if not isinstance(out_shape, tuple) or len(out_shape) != 2 or out_shape[-1] is None:
        raise ModelError(f"{path}: output shape {out_shape} is not (None, n_classes)",
                         "audit a classifier with one probability or logit vector output")
    n_out = int(out_shape[-1])
    if meta:
        model_classes = list(meta["classes"])
        prep = preprocessing or meta["preprocessing"]
    else:
        if classes is None:
            raise ModelError(f"{path}: no metadata sidecar names the model's classes",
                             "pass the data folder so its sorted class names can be assumed")
        model_classes = list(classes)
        prep = preprocessing or "unit"
        assumptions.append(
            f"no sidecar: classes assumed to be the data folder's in sorted order {model_classes}"
        )
        if preprocessing is None:
            assumptions.append("no sidecar: pixels assumed scaled to [0, 1] (the seed's text)")
    if len(model_classes) != n_out:
        raise ModelError(
            f"{path}: model has {n_out} outputs but {len(model_classes)} classes "
            f"{model_classes}",
            "the model was trained on other classes; audit it with matching data",
        )
    return Classifier(
        model=model,
        classes=model_classes,
        image_size=int(shape[1]),
        preprocessing=check_mode(prep),
        path=str(path),
        sha256=digest,
        meta=meta,
        assumptions=assumptions,
    )
