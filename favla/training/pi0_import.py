"""Initialize a model from a pi0 checkpoint in openpi's parameter layout (``--init-from PATH``).

openpi (Physical-Intelligence/openpi, JAX) stores the parameters of ``pi0_base`` as an orbax PyTree checkpoint at
``<ckpt>/params`` whose tree is ``{"params": {...}}`` (nnx checkpoints may carry a trailing ``value`` level). The
flattened ``/``-joined names are (``L`` = decoder depth, stacked; expert 1 = the action expert carries ``_1``)::

    PaliGemma/img/embedding/{kernel,bias}                 SigLIP patch conv, kernel [p, p, 3, W]
    PaliGemma/img/pos_embedding                           [1, n_patches, W]
    PaliGemma/img/Transformer/encoderblock/{LayerNorm_0,LayerNorm_1}/{scale,bias}
    PaliGemma/img/Transformer/encoderblock/MlpBlock_0/{Dense_0,Dense_1}/{kernel,bias}
    PaliGemma/img/Transformer/encoderblock/MultiHeadDotProductAttention_0/{query,key,value,out}/{kernel,bias}
    PaliGemma/img/Transformer/encoder_norm/{scale,bias}
    PaliGemma/img/head/{kernel,bias}                      projection to the VLM width
    PaliGemma/llm/embedder/input_embedding                [vocab, D]
    PaliGemma/llm/layers/attn/{q_einsum,kv_einsum,attn_vec_einsum}{,_1}/w
    PaliGemma/llm/layers/mlp{,_1}/{gating_einsum,linear}
    PaliGemma/llm/layers/{pre_attention_norm,pre_ffw_norm}{,_1}/scale
    PaliGemma/llm/final_norm{,_1}/scale
    {state_proj,action_in_proj,action_time_mlp_in,action_time_mlp_out,action_out_proj}/{kernel,bias}

The mapping from OUR parameter paths to these names is the rename table documented by the model
(``favla.models.model``); this module applies it:

- every model parameter whose openpi name exists in the checkpoint is taken from it (shape-checked; converted to
  the model's dtype);
- model parameters the table marks as new (force TCN, adapter, variance token/head, baseline extras, LoRA factors)
  keep their fresh initialization;
- anything else is an error listing the keys: model parameters that should have come from the checkpoint but are
  not in it, checkpoint keys the model does not use, and shape mismatches;
- TA-VLA widens ``action_in_proj``/``action_out_proj`` by the future-force channels: pi0's weights fill the leading
  slice, the extra rows/columns stay fresh.

:func:`load_pi0_params` (what ``--init-from`` runs) streams: it checks names and shapes from the metadata, then reads
one array at a time through tensorstore, largest first, converts it, places it and drops it, so host memory peaks near
the imported parameters themselves (``python -m experiments.bench_pi0_import``). :func:`load_openpi_flat` +
:func:`import_pi0` do the same mapping on the whole checkpoint in memory.

What a pi0-initialized model computes before any training (same inputs, same noise; tiny models, checked by
``tests/test_train.py`` where marked, the rest by a one-off script, max |diff| relative to the action scale):

- ``pi0``: exactly pi0's actions (tested, bit-identical).
- ``favla`` with ``use_prefix_force=False, use_variance_head=False``: exactly pi0 (tested, <= 1e-5) -- the force
  adapter's output projection is zero-initialized, so the fast expert starts as pi0's.
- ``forcevla``: exactly pi0 (0.0; the fusion output projection is zero-initialized).
- ``favla``, ``favla_adapter_only``, ``pi0_force``: NOT identical (~15%): the TCN force tokens (and FAVLA's variance
  query token) are extra prefix tokens that every prefix and suffix token attends to, which changes the softmax
  weights even though pi0's weights are untouched. Gating them would need an attention bias the model does not
  have; fine-tuning adapts quickly because everything else starts at pi0.
- ``ta_vla``: NOT identical (~17%): its force token is an extra suffix token the action tokens attend to.
"""

from __future__ import annotations

import json
import pathlib
import warnings
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
import tensorstore as ts
from jaxtyping import PyTree


class Pi0ImportError(ValueError):
    """The checkpoint does not match the model; the message lists the offending keys."""


def _key_name(k: Any) -> str:
    for attr in ("key", "name", "idx"):
        if hasattr(k, attr):
            return str(getattr(k, attr))
    return str(k)


def flatten(tree: PyTree) -> dict[str, Any]:
    """``{"a/b/c": leaf}`` for a nested-dict pytree."""
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        out["/".join(_key_name(k) for k in path)] = leaf
    return out


def unflatten_like(tree: PyTree, flat: dict[str, Any]) -> PyTree:
    """Rebuild ``tree``'s structure with leaves taken from ``flat`` (same keys as ``flatten(tree)``)."""
    paths_leaves, treedef = jax.tree_util.tree_flatten_with_path(tree)
    leaves = [flat["/".join(_key_name(k) for k in path)] for path, _ in paths_leaves]
    return jax.tree_util.tree_unflatten(treedef, leaves)


def params_dir(path: str | pathlib.Path) -> pathlib.Path:
    """The orbax params directory of an openpi checkpoint: ``path/params`` if it exists, else ``path``."""
    p = pathlib.Path(path).expanduser()
    if not p.exists():
        raise Pi0ImportError(f"init_from: {p} does not exist")
    if (p / "params").is_dir():
        return (p / "params").absolute()
    return p.absolute()


def load_openpi_flat(path: str | pathlib.Path) -> dict[str, np.ndarray]:
    """Read an openpi params checkpoint into ``{openpi_name: np.ndarray}``: the whole checkpoint in host memory at
    once, through orbax (the reference the streamed :func:`load_pi0_params` is tested against)."""
    d = params_dir(path)
    ckptr = ocp.PyTreeCheckpointer()
    try:
        meta = ckptr.metadata(d)
        tree_meta = getattr(meta, "item_metadata", None)
        tree_meta = meta.tree if tree_meta is None and hasattr(meta, "tree") else (tree_meta or meta)
        restore_args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), tree_meta)
        tree = ckptr.restore(d, args=ocp.args.PyTreeRestore(restore_args=restore_args))
    except Exception as e:  # orbax raises several types; all mean "not a readable params checkpoint"
        raise Pi0ImportError(f"init_from: cannot read an orbax params checkpoint at {d}: {e}") from e
    if isinstance(tree, dict) and set(tree) == {"params"}:
        tree = tree["params"]
    flat = {}
    for k, v in flatten(tree).items():
        if k.endswith("/value"):  # nnx.State leaves saved as {"value": array}
            k = k[: -len("/value")]
        flat[k] = np.asarray(v)
    return flat


def openpi_shapes(path: str | pathlib.Path) -> dict[str, tuple[int, ...]]:
    """``{openpi_name: shape}`` of an openpi params checkpoint, from its orbax metadata alone (no array is read)."""
    d = params_dir(path)
    try:
        meta = ocp.PyTreeCheckpointer().metadata(d)
        tree = getattr(meta, "item_metadata", None)
        tree = meta.tree if tree is None and hasattr(meta, "tree") else (tree or meta)
    except Exception as e:  # orbax raises several types; all mean "not a readable params checkpoint"
        raise Pi0ImportError(f"init_from: {d} is not an orbax params checkpoint in openpi's layout "
                             f"(<ckpt>/params holding {{'params': ...}}): {e}") from None
    not_params = Pi0ImportError(f"init_from: {d} is not an orbax params checkpoint in openpi's layout "
                                "(<ckpt>/params holding {'params': ...}): no arrays in its metadata")
    if isinstance(tree, dict) and set(tree) == {"params"}:
        tree = tree["params"]
    out = {}
    for k, v in flatten(tree).items():
        if k.endswith("/value"):
            k = k[: -len("/value")]
        shape = getattr(v, "shape", None)
        if shape is None or not k:
            raise not_params
        out[k] = tuple(int(n) for n in shape)
    if not out:
        raise not_params
    if all(k.startswith("params/") for k in out):  # the {"params": ...} level of a metadata mapping
        out = {k[len("params/"):]: v for k, v in out.items()}
    return out


def _fit_problems(where: str, missing, unused, mismatched) -> list[str]:
    """The ways a checkpoint does not fit the model, one phrase each (missing / unused / wrong-shape entries)."""
    problems = []
    if missing:
        problems.append(f"model parameters not found in the {where} ({len(missing)}): " + ", ".join(sorted(missing)))
    if unused:
        problems.append(f"{where} keys the model does not use ({len(unused)}): " + ", ".join(unused))
    if mismatched:
        problems.append(f"shape mismatches ({len(mismatched)}): " + ", ".join(sorted(mismatched)))
    return problems


def check_pi0_checkpoint(path: str | pathlib.Path, abstract_params: PyTree) -> dict[str, tuple[int, ...]]:
    """Check before any model is built that the checkpoint at ``path`` fits ``abstract_params`` (the model's
    ``jax.eval_shape`` tree): the path exists, it is an openpi params checkpoint, and every name and shape the
    import needs is there (what :func:`import_pi0` would refuse, found from the metadata in seconds rather than
    after initialising the model). Returns the checkpoint's shapes; raises ``Pi0ImportError``."""
    shapes = openpi_shapes(path)
    ours = flatten(abstract_params)
    unknown = sorted(p for p in ours if openpi_name(p) == UNKNOWN)
    missing, mismatched, used = [], [], set()
    for p, leaf in ours.items():
        name = openpi_name(p)
        if name is None or name == UNKNOWN:
            continue
        if name not in shapes:
            missing.append(f"{p} (expects {name})")
            continue
        used.add(name)
        if shapes[name] != tuple(leaf.shape) and not _widened(name, tuple(leaf.shape), shapes[name]):
            mismatched.append(f"{name}: checkpoint {shapes[name]} vs model {p} {tuple(leaf.shape)}")
    unused = sorted(set(shapes) - used)
    problems = []
    where = f"checkpoint {params_dir(path)}"
    if unknown:
        problems.append(f"model parameters neither in the pi0 rename table nor expected new ({len(unknown)}): "
                        + ", ".join(unknown))
    problems += _fit_problems(where, missing, unused, mismatched)
    if problems:
        raise Pi0ImportError("init_from: the checkpoint does not fit the model (use the model size and overrides it "
                             "was trained with, e.g. --model-size full): " + "; ".join(problems))
    return shapes


def save_openpi_flat(path: str | pathlib.Path, flat: dict[str, np.ndarray]) -> pathlib.Path:
    """Write ``{openpi_name: array}`` as an openpi-style params checkpoint at ``path/params`` (tree
    ``{"params": nested}``). Used by tests to build a small checkpoint in openpi's layout."""
    nested: dict[str, Any] = {}
    for k, v in flat.items():
        node = nested
        parts = k.split("/")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = np.asarray(v)
    out = pathlib.Path(path).absolute() / "params"
    ocp.PyTreeCheckpointer().save(out, {"params": nested})
    return out


def map_params(
    src: dict[str, np.ndarray],
    target: PyTree,
    to_openpi: Callable[[str], str | None],
    *,
    where: str = "checkpoint",
) -> tuple[PyTree, dict[str, list[str]]]:
    """Copy ``src`` (openpi names) into ``target`` (our tree) through ``to_openpi``.

    ``to_openpi(our_path) -> openpi_name | None`` (None: the parameter is new and keeps its value in ``target``).
    ``to_openpi`` may also return a ``(name, transform)`` pair where ``transform(np.ndarray) -> np.ndarray`` adapts
    the stored array to our layout. Returns (params, report) where report has ``loaded`` and ``fresh`` key lists.
    Raises ``Pi0ImportError`` listing missing / unused / mis-shaped keys.
    """
    ours = flatten(target)
    out: dict[str, Any] = {}
    loaded, fresh, missing, mismatched = [], [], [], []
    used: set[str] = set()
    for path, leaf in ours.items():
        spec = to_openpi(path)
        if spec is None:
            out[path] = leaf
            fresh.append(path)
            continue
        name, transform = spec if isinstance(spec, tuple) else (spec, None)
        if name not in src:
            missing.append(f"{path} (expects {name})")
            out[path] = leaf
            continue
        arr = src[name]
        if transform is not None:
            arr = transform(arr)
        used.add(name)
        if tuple(arr.shape) != tuple(leaf.shape):
            mismatched.append(f"{name}: checkpoint {tuple(arr.shape)} vs model {path} {tuple(leaf.shape)}")
            out[path] = leaf
            continue
        out[path] = np.asarray(arr).astype(leaf.dtype)
        loaded.append(path)
    unused = sorted(set(src) - used)
    problems = []
    problems += _fit_problems(where, missing, unused, mismatched)
    if problems:
        raise Pi0ImportError("pi0 import failed:\n  " + "\n  ".join(problems))
    return unflatten_like(target, out), {"loaded": sorted(loaded), "fresh": sorted(fresh)}


NEW_TOP_LEVEL = ("force_tokenizer", "force_proj", "force_adapter", "variance_head", "ta_vla", "forcevla")
"""Top-level parameter groups that pi0 does not have: they keep their fresh (zero-init / gated) values."""

_VISION_LAYER = {"ln_1": "LayerNorm_0", "ln_2": "LayerNorm_1", "attn": "MultiHeadDotProductAttention_0"}
_VISION_MLP = {"fc1": "Dense_0", "fc2": "Dense_1"}
_ACTION_IO = ("state_proj", "action_in_proj", "action_time_mlp_in", "action_time_mlp_out", "action_out_proj")
UNKNOWN = "<unknown>"


def openpi_name(path: str) -> str | None:
    """openpi name of our parameter ``path`` (the rename table of ``favla.models.model``), None for a parameter pi0
    does not have (new module or LoRA factor), or ``UNKNOWN`` for a path the table does not cover."""
    parts = path.split("/")
    if parts[-1] in ("lora_a", "lora_b"):
        return None
    top = parts[0]
    if top in NEW_TOP_LEVEL:
        return None
    if top in ("vlm", "expert"):
        sfx = "" if top == "vlm" else "_1"
        rest = parts[1:]
        if rest == ["embedder", "input_embedding"] and top == "vlm":
            return "PaliGemma/llm/embedder/input_embedding"
        if rest == ["final_norm", "scale"]:
            return f"PaliGemma/llm/final_norm{sfx}/scale"
        if len(rest) == 3 and rest[0] == "layers" and rest[1] in ("pre_attention_norm", "pre_ffw_norm") \
                and rest[2] == "scale":
            return f"PaliGemma/llm/layers/{rest[1]}{sfx}/scale"
        if len(rest) == 4 and rest[:2] == ["layers", "attn"] and rest[3] == "w" \
                and rest[2] in ("q_einsum", "kv_einsum", "attn_vec_einsum"):
            return f"PaliGemma/llm/layers/attn/{rest[2]}{sfx}/w"
        if len(rest) == 4 and rest[:2] == ["layers", "mlp"] and rest[3] == "w" and rest[2] in ("gating_einsum", "linear"):
            return f"PaliGemma/llm/layers/mlp{sfx}/{rest[2]}"
        return UNKNOWN
    if top == "vision":
        rest = parts[1:]
        if rest in (["embedding", "kernel"], ["embedding", "bias"], ["pos_embedding"]):
            return "PaliGemma/img/" + "/".join(rest)
        if len(rest) == 2 and rest[0] == "head":
            return f"PaliGemma/img/head/{rest[1]}"
        if len(rest) == 3 and rest[:2] == ["encoder", "encoder_norm"]:
            return f"PaliGemma/img/Transformer/encoder_norm/{rest[2]}"
        if len(rest) >= 4 and rest[:2] == ["encoder", "layers"]:
            blk = "PaliGemma/img/Transformer/encoderblock"
            if rest[2] in ("ln_1", "ln_2") and len(rest) == 4:
                return f"{blk}/{_VISION_LAYER[rest[2]]}/{rest[3]}"
            if rest[2] == "attn" and len(rest) == 5 and rest[3] in ("query", "key", "value", "out"):
                return f"{blk}/MultiHeadDotProductAttention_0/{rest[3]}/{rest[4]}"
            if rest[2] == "mlp" and len(rest) == 5 and rest[3] in _VISION_MLP:
                return f"{blk}/MlpBlock_0/{_VISION_MLP[rest[3]]}/{rest[4]}"
        return UNKNOWN
    if top == "action_io" and len(parts) == 3 and parts[1] in _ACTION_IO and parts[2] in ("kernel", "bias"):
        return f"{parts[1]}/{parts[2]}"
    return UNKNOWN


def to_our_layout(flat_ours: dict[str, Any]) -> dict[str, str]:
    """``{openpi_name: our_path}`` for every parameter of ``flat_ours`` that pi0 has (used to WRITE a checkpoint in
    openpi's layout from our params, e.g. for tests or exporting)."""
    out = {}
    for path in flat_ours:
        name = openpi_name(path)
        if name is None:
            continue
        if name == UNKNOWN:
            raise Pi0ImportError(f"parameter {path} has no openpi name in the rename table")
        out[name] = path
    return out


def _widened(name: str, our_shape: tuple[int, ...], src_shape: tuple[int, ...]) -> bool:
    """TA-VLA widens action_in_proj's input and action_out_proj's output by the future-force channels: the pi0 part
    of such a weight is copied into the leading slice and the extra rows/columns stay fresh."""
    if name not in ("action_in_proj/kernel", "action_out_proj/kernel", "action_out_proj/bias"):
        return False
    if len(our_shape) != len(src_shape):
        return False
    diff = [i for i, (a, b) in enumerate(zip(our_shape, src_shape)) if a != b]
    return len(diff) == 1 and our_shape[diff[0]] > src_shape[diff[0]]


def import_pi0(src: dict[str, np.ndarray], params: PyTree, *, where: str = "checkpoint"
               ) -> tuple[PyTree, dict[str, list[str]]]:
    """Map openpi-named arrays ``src`` into ``params`` (our freshly initialized tree). Returns (params, report with
    ``loaded``/``fresh``/``widened`` path lists). Raises ``Pi0ImportError`` listing unknown, missing, unused and
    mis-shaped keys."""
    ours = flatten(params)
    unknown = sorted(p for p in ours if openpi_name(p) == UNKNOWN)
    if unknown:
        raise Pi0ImportError(
            f"pi0 import failed: model parameters neither in the pi0 rename table nor expected new ({len(unknown)}): "
            + ", ".join(unknown)
        )
    widened: list[str] = []

    def spec(path: str):
        name = openpi_name(path)
        if name is None or name not in src:
            return name
        leaf = ours[path]
        if _widened(name, tuple(leaf.shape), tuple(src[name].shape)):
            widened.append(path)
            src_arr = src[name]

            def embed(a, leaf=leaf):
                out = np.array(jax.device_get(leaf), dtype=np.float32)
                out[tuple(slice(0, n) for n in src_arr.shape)] = a
                return out

            return name, embed
        return name

    new, report = map_params(src, params, spec, where=where)
    report["widened"] = sorted(widened)
    return new, report


# ------------------------------------------------------------------------------------------------ streamed import
_WIDENABLE = ("action_in_proj/kernel", "action_out_proj/kernel", "action_out_proj/bias")
"""openpi names whose fresh value the import may still need (TA-VLA widens them: see :func:`_widened`)."""


def without_pi0_leaves(params: PyTree) -> PyTree:
    """``params`` with every leaf that :func:`load_pi0_params` takes from a pi0 checkpoint replaced by its
    ``jax.ShapeDtypeStruct`` (shape and dtype only), so that the fresh values are freed before the checkpoint is read.
    The leaves pi0 lacks (new modules, LoRA factors) and the three that TA-VLA widens stay as they are. Rebind the
    caller's variable to the result (``params = without_pi0_leaves(params)``): the old tree holds the arrays."""
    def keep_or_shape(path, leaf):
        name = openpi_name("/".join(_key_name(k) for k in path))
        if name is None or name == UNKNOWN or name in _WIDENABLE:
            return leaf
        return jax.ShapeDtypeStruct(leaf.shape, leaf.dtype)

    return jax.tree_util.tree_map_with_path(keep_or_shape, params)


class _LeafReader:
    """Reads the arrays of an orbax PyTree checkpoint one at a time, through the tensorstore (zarr, OCDBT or one
    directory per array) that orbax wrote them to, as its ``_METADATA`` file records."""

    def __init__(self, d: pathlib.Path):
        self.dir = d
        meta = json.loads((d / "_METADATA").read_text())
        self.use_ocdbt = bool(meta.get("use_ocdbt", True))
        self.driver = "zarr3" if meta.get("use_zarr3") else "zarr"
        self.param_names: dict[str, str] = {}  # openpi name -> orbax's parameter name (the keys joined by ".")
        for entry in meta["tree_metadata"].values():
            if entry.get("value_metadata", {}).get("skip_deserialize"):
                continue
            keys = [str(k["key"]) for k in entry["key_metadata"]]
            name = keys[1:] if keys[:1] == ["params"] else keys
            name = name[:-1] if name[-1:] == ["value"] else name  # nnx.State leaves saved as {"value": array}
            self.param_names["/".join(name)] = ".".join(keys)

    def read(self, name: str) -> np.ndarray:
        param = self.param_names.get(name)
        if param is None:
            raise Pi0ImportError(f"init_from: {name} is in the checkpoint's orbax metadata but not in {self.dir}/"
                                 "_METADATA; rewrite the checkpoint with orbax (its _METADATA lists every array)")
        if self.use_ocdbt:
            kvstore = {"driver": "ocdbt", "base": f"file://{self.dir}", "path": param}
        else:
            kvstore = {"driver": "file", "path": str(self.dir / param)}
        try:
            return ts.open({"driver": self.driver, "kvstore": kvstore}, read=True).result().read().result()
        except Exception as e:  # tensorstore raises ValueError / OSError subclasses; all mean "cannot read it"
            raise Pi0ImportError(f"init_from: cannot read {name} ({param}) from the checkpoint at {self.dir}: "
                                 f"{' '.join(str(e).split())}; check that the checkpoint copy is complete (copy "
                                 "it with cp -a)") from None


def load_pi0_params(path: str | pathlib.Path, params: PyTree, model_cfg: Any | None = None, *,
                    shardings: PyTree | jax.sharding.Sharding | None = None) -> PyTree:
    """``params`` (freshly initialized for the model) with every pi0 weight replaced by the checkpoint's at ``path``,
    read one array at a time.

    Host memory: each checkpoint array is read (its compressed bytes and the decoded array: ~2x the array at most),
    converted to the model's dtype, placed and dropped before the next, largest first, so the peak is about the
    imported parameters plus twice one of the smaller arrays (``experiments/results/pi0_import_ram.md``: <= 1.3x the
    checkpoint on the CPU, where the placed parameters are host memory too). That holds only if the fresh values of
    the replaced leaves are gone: pass ``without_pi0_leaves(params)`` (the leaves pi0 covers may be
    ``jax.ShapeDtypeStruct``; the others must be arrays).

    ``shardings``: where each imported leaf goes (a pytree of ``jax.sharding.Sharding`` like ``params``, or one for
    all); None keeps the leaves as host ``np.ndarray``. The names and shapes are checked first, from the metadata
    (:func:`check_pi0_checkpoint`: one ``Pi0ImportError`` listing every problem). The values are those of
    :func:`import_pi0` of :func:`load_openpi_flat`, which holds the whole checkpoint in memory. ``model_cfg`` is
    accepted for symmetry with the model API; the mapping depends only on parameter paths."""
    del model_cfg
    d = params_dir(path)
    shapes = check_pi0_checkpoint(path, params)
    try:
        reader = _LeafReader(d)
    except (OSError, ValueError, KeyError, TypeError) as e:  # no _METADATA or another layout: orbax reads it whole
        warnings.warn(f"init_from: {d} has no readable orbax _METADATA ({e}); reading the whole checkpoint into host "
                      "memory at once", stacklevel=2)
        reader = None
    ours = flatten(params)
    if shardings is None or isinstance(shardings, jax.sharding.Sharding):
        where = {p: shardings for p in ours}
    else:
        where = flatten(shardings)
    abstract = sorted(p for p, leaf in ours.items() if isinstance(leaf, jax.ShapeDtypeStruct)
                      and (openpi_name(p) in (None, UNKNOWN) or _widened_leaf(p, leaf, shapes)))
    if abstract:
        raise Pi0ImportError(f"params: {len(abstract)} leaves that keep their fresh value are jax.ShapeDtypeStruct "
                             f"({', '.join(abstract)}); pass the initialized arrays for them (without_pi0_leaves "
                             "keeps them)")
    src = load_openpi_flat(path) if reader is None else None
    out: dict[str, Any] = {}
    for p in sorted(ours, key=lambda p: -_nbytes(ours[p])):  # largest first: read while little is placed yet
        leaf = ours[p]
        name = openpi_name(p)
        if name is None:
            out[p] = np.asarray(jax.device_get(leaf)) if where[p] is None else jax.device_put(leaf, where[p])
            continue
        arr = src[name] if src is not None else reader.read(name)
        if _widened_leaf(p, leaf, shapes):
            full = np.array(jax.device_get(leaf), dtype=np.float32)
            full[tuple(slice(0, n) for n in arr.shape)] = arr
            arr = full
        arr = np.asarray(arr).astype(leaf.dtype, copy=False)
        out[p] = arr if where[p] is None else jax.device_put(arr, where[p])
        ours[p] = arr = None  # this leaf's fresh value and its host copy go before the next one is read
        if where[p] is not None:
            out[p].block_until_ready()  # the transfer holds the host copy until it is done
    return unflatten_like(params, out)


def _widened_leaf(path: str, leaf: Any, shapes: dict[str, tuple[int, ...]]) -> bool:
    name = openpi_name(path)
    return name in shapes and _widened(name, tuple(leaf.shape), shapes[name])


def _nbytes(leaf: Any) -> int:
    return int(np.prod(leaf.shape)) * np.dtype(leaf.dtype).itemsize
