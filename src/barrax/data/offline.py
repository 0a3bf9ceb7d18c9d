"""Offline datasets on disk: Minari datasets written and read as D4RL-style arrays, and D4RL `.hdf5` / `.npz` files.

A dataset in memory is a dict of numpy arrays with the D4RL keys (see `check_arrays`). Episodes are the consecutive
runs of rows that end at a row with `terminals | timeouts`; the last episode may end with neither (it was cut by a size
budget) and is simply truncated.

On disk, `save` writes a Minari dataset (Minari 0.5's hdf5 layout: `<root>/<dataset_id>/data/main_data.hdf5` and
`metadata.json`), so `minari.load_dataset(dataset_id)` opens it when `MINARI_DATASETS_PATH=<root>`. Each Minari
episode holds its observation rows plus the final next observation; barrax's own metadata sits under the key
`"barrax"` of Minari's `metadata.json`, and `costs` (if any) under the episode's `infos/costs`, aligned with Minari's
infos (length steps + 1, entry 0 for the reset, entry t + 1 for step t).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .._errors import BarraxError

REQUIRED_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")
"""The D4RL keys every dataset has."""
OPTIONAL_KEYS = ("costs",)
"""DSRL's per-transition cost (1.0 on the transition that enters the unsafe set)."""
_BOOL_KEYS = ("terminals", "timeouts")
_NDIM = {"observations": 2, "actions": 2, "next_observations": 2}
_ID_RE = re.compile(r"^(?:(?P<namespace>[-_\w][-_\w/]*[-_\w]+)/)?(?P<name>[-_\w]+?)-v(?P<version>\d+)$")
_EPISODE_KEYS = (b"observations", b"actions", b"rewards", b"terminations", b"truncations")


def data_dir() -> Path:
    """Where barrax keeps its datasets: `$BARRAX_DATA` if set, else `<cache>/barrax/data`.

    `<cache>` is `$XDG_CACHE_HOME` if set, else `~/.cache`. The directory is not created here.
    """
    if os.environ.get("BARRAX_DATA"):
        return Path(os.environ["BARRAX_DATA"]).expanduser()
    cache = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(cache) / "barrax" / "data"


def check_arrays(arrays, where: str) -> dict[str, np.ndarray]:
    """Validated D4RL arrays: the keys of `REQUIRED_KEYS` (plus optional `costs`), cast to their dtypes.

    `observations` and `next_observations` are (N, obs_dim) float32, `actions` (N, act_dim) float32, `rewards` and
    `costs` (N,) float32, `terminals` and `timeouts` (N,) bool (numbers are accepted if they are 0 or 1); N >= 1 and
    every float is finite. Raises `BarraxError` naming `where`, the key and what was expected.
    """
    if not isinstance(arrays, Mapping):
        raise BarraxError(
            f"{where}: a dataset is a dict of arrays with keys {', '.join(REQUIRED_KEYS)}, got {type(arrays).__name__}"
        )
    missing = [k for k in REQUIRED_KEYS if k not in arrays]
    if missing:
        raise BarraxError(f"{where}: missing key(s) {', '.join(missing)}; a dataset needs {', '.join(REQUIRED_KEYS)}")
    unknown = sorted(set(arrays) - set(REQUIRED_KEYS) - set(OPTIONAL_KEYS))
    if unknown:
        raise BarraxError(
            f"{where}: unknown key(s) {', '.join(map(str, unknown))}; allowed: {', '.join(REQUIRED_KEYS + OPTIONAL_KEYS)}"
        )
    out = {}
    for key in REQUIRED_KEYS + OPTIONAL_KEYS:
        if key not in arrays:
            continue
        value = np.asarray(arrays[key])
        if value.dtype.kind not in "biuf":
            raise BarraxError(f"{where}: {key} has dtype {value.dtype}; expected numbers")
        ndim = _NDIM.get(key, 1)
        if value.ndim != ndim:
            shape = "(N, obs_dim)" if key.endswith("observations") else "(N, act_dim)" if key == "actions" else "(N,)"
            raise BarraxError(f"{where}: {key} has shape {value.shape}; expected {shape}")
        if key in _BOOL_KEYS:
            if value.dtype.kind != "b":
                if not np.isin(value, (0, 1)).all():
                    raise BarraxError(f"{where}: {key} must be booleans (or 0/1), got values {np.unique(value)[:5]}")
                value = value.astype(bool)
        else:
            with np.errstate(over="ignore", invalid="ignore"):
                value = np.ascontiguousarray(value, dtype=np.float32)
            finite = np.isfinite(value)
            if not finite.all():
                row = int(np.argwhere(~finite)[0][0])
                raise BarraxError(f"{where}: {key} has a non-finite value (NaN or inf, or too large for float32) at row {row}")
        out[key] = value
    n = len(out["observations"])
    if n < 1:
        raise BarraxError(f"{where}: the dataset is empty; expected at least 1 transition")
    lengths = {k: len(v) for k, v in out.items()}
    if len(set(lengths.values())) != 1:
        raise BarraxError(f"{where}: keys have different lengths {lengths}; expected one length N for all")
    if out["next_observations"].shape != out["observations"].shape:
        raise BarraxError(
            f"{where}: next_observations has shape {out['next_observations'].shape}; expected the shape of observations "
            f"{out['observations'].shape}"
        )
    return out


def concat(parts: list) -> dict[str, np.ndarray]:
    """The datasets of `parts` one after the other (e.g. the "mixed" expert + medium + random datasets).

    Observation and action dims must agree; `costs` is kept only if every part has it, else it is an error. A part
    whose last episode was cut (neither terminal nor timeout on its last row) gets a timeout there, so that it does not
    run into the next part's first episode.
    """
    if not isinstance(parts, list | tuple) or not parts:
        raise BarraxError(f"concat: expected a non-empty list of datasets, got {parts!r:.80}")
    checked = [check_arrays(p, f"concat part {i}") for i, p in enumerate(parts)]
    dims = [(p["observations"].shape[1], p["actions"].shape[1]) for p in checked]
    if len(set(dims)) != 1:
        listed = ", ".join(f"part {i}: obs_dim {o}, act_dim {a}" for i, (o, a) in enumerate(dims))
        raise BarraxError(f"concat: observation/action dims differ ({listed}); every part needs the same dims")
    with_costs = ["costs" in p for p in checked]
    if any(with_costs) and not all(with_costs):
        raise BarraxError(f"concat: parts {[i for i, c in enumerate(with_costs) if not c]} have no costs but others do")
    out = {k: np.concatenate([p[k] for p in checked]) for k in checked[0]}
    ends = np.cumsum([len(p["observations"]) for p in checked])[:-1] - 1
    out["timeouts"][ends] |= ~out["terminals"][ends]
    return out


# ---------------------------------------------------------------------------------------------------------- save


def _parse_id(dataset_id) -> tuple[str | None, str, int]:
    match = _ID_RE.fullmatch(dataset_id) if isinstance(dataset_id, str) else None
    if match is None or "//" in dataset_id:
        raise BarraxError(
            f"bad dataset id {dataset_id!r}; Minari ids are (namespace/)name-vN with letters, digits, '-' and '_' "
            "(e.g. barrax/hopper-medium-v0)"
        )
    return match["namespace"], match["name"], int(match["version"])


def check_id(dataset_id) -> str:
    """`dataset_id` if it is a Minari id `(namespace/)name-vN`; a `BarraxError` saying what an id looks like otherwise."""
    _parse_id(dataset_id)
    return dataset_id


def _jsonable(metadata, where: str) -> dict:
    if metadata is None:
        return {}
    if not isinstance(metadata, Mapping):
        raise BarraxError(f"{where}: metadata must be a dict, got {type(metadata).__name__}")

    def convert(obj):
        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, np.ndarray):
            return obj.tolist()
        if isinstance(obj, Path):
            return str(obj)
        raise TypeError(f"{type(obj).__name__} ({obj!r:.60})")

    try:
        return json.loads(json.dumps(dict(metadata), default=convert))
    except (TypeError, ValueError) as e:
        raise BarraxError(f"{where}: metadata must be JSON-serializable (numbers, strings, lists, dicts); got {e}") from e


def _spaces(arrays, env_id, where):
    import gymnasium

    obs_dim, act_dim = arrays["observations"].shape[1], arrays["actions"].shape[1]
    obs_space = gymnasium.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
    act_space = gymnasium.spaces.Box(-np.inf, np.inf, (act_dim,), np.float32)
    if env_id is None:
        return None, obs_space, act_space
    try:
        spec = gymnasium.spec(env_id) if isinstance(env_id, str) else env_id
        env = gymnasium.make(spec)
    except Exception as e:  # gymnasium raises several error types for unknown or unmakeable ids
        raise BarraxError(f"{where}: env_id {env_id!r} is not a gymnasium env that can be made here: {e}") from e
    try:
        shapes = (env.observation_space.shape, env.action_space.shape)
        if shapes != ((obs_dim,), (act_dim,)):
            raise BarraxError(
                f"{where}: {env_id}'s observation/action shapes are {shapes}; the arrays have ({obs_dim},), ({act_dim},)"
            )
        # flat Box spaces, as the shapes say (n,) of both; the env's bounds, with the arrays' float32 dtype (what is stored)
        assert isinstance(env.observation_space, gymnasium.spaces.Box) and isinstance(env.action_space, gymnasium.spaces.Box)
        low, high = (np.asarray(b, np.float32) for b in (env.observation_space.low, env.observation_space.high))
        obs_space = gymnasium.spaces.Box(low, high, (obs_dim,), np.float32)
        low, high = (np.asarray(b, np.float32) for b in (env.action_space.low, env.action_space.high))
        act_space = gymnasium.spaces.Box(low, high, (act_dim,), np.float32)
    finally:
        env.close()
    return spec, obs_space, act_space


def _episode_bounds(arrays) -> tuple[np.ndarray, np.ndarray]:
    """Start and stop rows of the Minari episodes: episode ends, plus any row whose next_obs isn't the next row's obs."""
    obs, nxt = arrays["observations"], arrays["next_observations"]
    cut = arrays["terminals"] | arrays["timeouts"]
    cut[:-1] |= np.any(nxt[:-1].view(np.uint32) != obs[1:].view(np.uint32), axis=1)  # bitwise, so the round trip is exact
    cut[-1] = True
    stops = np.flatnonzero(cut) + 1
    return np.concatenate([[0], stops[:-1]]), stops


def _write_dataset(group_id, name: bytes, data: np.ndarray):
    import h5py

    data = np.ascontiguousarray(data)
    space = h5py.h5s.create_simple(data.shape)
    dset = h5py.h5d.create(group_id, name, h5py.h5t.py_create(data.dtype, logical=True), space)
    dset.write(h5py.h5s.ALL, h5py.h5s.ALL, data)


def _write_episodes(path: Path, arrays) -> int:
    """Write the episodes in Minari's hdf5 layout (`episode_<i>` groups); h5py's low-level API, for speed."""
    import h5py

    starts, stops = _episode_bounds(arrays)
    obs, nxt, costs = arrays["observations"], arrays["next_observations"], arrays.get("costs")
    with h5py.File(path, "w", libver="latest") as f:  # the newer group format makes many small episodes fast
        for i, (s, e) in enumerate(zip(starts.tolist(), stops.tolist())):
            group = f.create_group(f"episode_{i}")
            group.attrs["id"] = i
            group.attrs["total_steps"] = e - s
            gid = group.id
            _write_dataset(gid, b"observations", np.concatenate([obs[s:e], nxt[e - 1 : e]]))
            _write_dataset(gid, b"actions", arrays["actions"][s:e])
            _write_dataset(gid, b"rewards", arrays["rewards"][s:e])
            _write_dataset(gid, b"terminations", arrays["terminals"][s:e])
            _write_dataset(gid, b"truncations", arrays["timeouts"][s:e])
            if costs is not None:
                _write_dataset(
                    f.create_group(f"episode_{i}/infos").id, b"costs", np.concatenate([[0.0], costs[s:e]]).astype(np.float32)
                )
        f.flush()
    return len(starts)


def _fsync(path: Path):
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _build(tmp: Path, dataset_id: str, arrays, spec, obs_space, act_space, metadata: dict):
    import minari
    from minari.dataset.minari_storage import MinariStorage

    data = tmp / "data"
    storage = MinariStorage.new(data, observation_space=obs_space, action_space=act_space, env_spec=spec, data_format="hdf5")
    episodes = _write_episodes(data / "main_data.hdf5", arrays)
    description = metadata.get("description")
    storage.update_metadata(
        {
            "dataset_id": dataset_id,
            "minari_version": minari.__version__,
            "description": description if isinstance(description, str) else f"barrax offline dataset {dataset_id}",
            "total_episodes": episodes,
            "total_steps": len(arrays["rewards"]),
            "dataset_size": storage.get_size(),
            "barrax": metadata,
        }
    )
    for file in (data / "main_data.hdf5", data / "metadata.json", data, tmp):
        _fsync(file)


def _ensure_namespaces(root: Path, namespace: str | None):
    """Minari's namespace marker files (`namespace_metadata.json`), as `minari.create_dataset_from_buffers` writes."""
    if namespace is None:
        return
    parts = namespace.split("/")
    for i in range(1, len(parts) + 1):
        directory = root.joinpath(*parts[:i])
        directory.mkdir(parents=True, exist_ok=True)
        marker = directory / "namespace_metadata.json"
        if not marker.exists():
            marker.write_text("{}")


def save(dataset_id: str, arrays, *, env_id=None, metadata: dict | None = None, root=None, overwrite: bool = False) -> Path:
    """Write `arrays` as the Minari dataset `dataset_id` under `root` (default `data_dir()`); returns its directory.

    `dataset_id` is a Minari id, `(namespace/)name-vN` (e.g. `barrax/hopper-medium-v0`). `env_id` is the gymnasium
    id (or `EnvSpec`) the data came from, e.g. `"Hopper-v5"`: it is recorded as Minari's `env_spec`, and its spaces'
    shapes must match the arrays; without it the spaces are unbounded float32 Boxes of the arrays' dims.
    `metadata` (JSON-serializable: behaviour policy, its return, kind, seed, steps, violations, ...) comes back from
    `load`; numpy scalars and arrays become numbers and lists, tuples lists.

    The dataset is built in a hidden temporary directory beside its final place and renamed into place only when
    complete, so a crash never leaves a partial dataset under the final name. An existing dataset is replaced only
    with `overwrite=True` (it is moved aside, the new one renamed in, the old one deleted).

    Episodes are the runs ending at `terminals | timeouts`; a row whose `next_observations` is not the next row's
    observation also ends a Minari episode (with neither flag), so every dataset round-trips exactly through `load`.
    """
    namespace, _, _ = _parse_id(dataset_id)
    where = f"save {dataset_id}"
    arrays = check_arrays(arrays, where)
    metadata = _jsonable(metadata, where)
    try:
        import h5py  # noqa: F401
    except ImportError as e:
        raise BarraxError("saving Minari datasets needs h5py: pip install h5py (or minari[hdf5])") from e
    spec, obs_space, act_space = _spaces(arrays, env_id, where)
    root = Path(root).expanduser() if root is not None else data_dir()
    final = root.joinpath(*dataset_id.split("/"))
    if final.exists() and not overwrite:
        raise BarraxError(f"{where}: a dataset already exists at {final}; pass overwrite=True to replace it")
    if final.exists() and not (final / "data").is_dir():
        raise BarraxError(f"{where}: {final} exists and is not a Minari dataset (no data/); refusing to replace it")
    _ensure_namespaces(root, namespace)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=final.parent))
    try:
        _build(tmp, dataset_id, arrays, spec, obs_space, act_space, metadata)
        if final.exists():
            if not overwrite:
                raise BarraxError(f"{where}: a dataset appeared at {final} while writing; pass overwrite=True to replace it")
            old = final.parent / f".{final.name}.old-{uuid.uuid4().hex[:8]}"
            os.rename(final, old)
            try:
                os.rename(tmp, final)
            except BaseException:
                os.rename(old, final)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            try:
                os.rename(tmp, final)
            except OSError as e:
                raise BarraxError(f"{where}: could not move the new dataset to {final}: {e}") from e
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


# ---------------------------------------------------------------------------------------------------------- load


def _minari_root() -> Path:
    """Minari's local storage, without creating it (`minari.storage.get_dataset_path` would)."""
    return Path(os.environ.get("MINARI_DATASETS_PATH") or os.path.join(os.path.expanduser("~"), ".minari", "datasets"))


def load(source, *, root=None) -> tuple[dict[str, np.ndarray], dict]:
    """The D4RL arrays (checked by `check_arrays`) and metadata of `source`.

    `source` is one of:
    - a dataset id saved by `save` under `root` (default `data_dir()`),
    - a Minari dataset id in Minari's local storage (`$MINARI_DATASETS_PATH`, default `~/.minari/datasets`), e.g.
      `mujoco/hopper/medium-v0` after `minari download`,
    - a path to a Minari dataset directory (the one holding `data/`, or `data/` itself, or its `main_data.hdf5`),
    - a path to a D4RL-style `.hdf5`/`.h5` file or an `.npz` with the D4RL keys at the top level.

    A string that is a valid dataset id is looked up as an id first, then as a path. Minari episodes become rows
    (obs[t], action[t], reward[t], obs[t+1]), `terminations`/`truncations` become `terminals`/`timeouts`, and
    `infos/costs` (if every episode has it) `costs`.

    D4RL files without `next_observations`: next_obs is taken from the following row within an episode, and each
    episode's last row (a terminal, a timeout or the file's last row) is dropped, since its successor is unknown; the
    row before it then gets a timeout. Such files therefore lose their terminal transitions (use D4RL's -v2 files or
    Minari's datasets, which keep them). The metadata says how many rows were dropped.

    The metadata is what `save` stored for barrax datasets; for others a dict with `source` and `format` (and Minari's
    `dataset_id`, `env_id`). Any bad or unreadable source raises `BarraxError` naming it and the problem.
    """
    if not isinstance(source, str | os.PathLike):
        raise BarraxError(f"load: expected a dataset id or a path, got {type(source).__name__}")
    if isinstance(source, str) and _ID_RE.fullmatch(source) and "//" not in source:
        base = Path(root).expanduser() if root is not None else data_dir()
        places = [
            (base, "barrax's data dir (root=, $BARRAX_DATA)"),
            (_minari_root(), "Minari's local datasets ($MINARI_DATASETS_PATH)"),
        ]
        for place, _ in places:
            directory = place.joinpath(*source.split("/"))
            if (directory / "data").is_dir():
                return _load_minari(directory / "data", source)
        if not Path(source).exists():
            looked = "; ".join(f"{p.joinpath(*source.split('/'))} ({what})" for p, what in places)
            raise BarraxError(f"unknown dataset {source!r}: not found in {looked}, and no such file")
    path = Path(source).expanduser()
    if not path.exists():
        raise BarraxError(f"load {source}: no such file, dataset directory or dataset id")
    if path.is_dir():
        if (path / "data" / "metadata.json").is_file():
            return _load_minari(path / "data", source)
        if (path / "metadata.json").is_file():
            return _load_minari(path, source)
        raise BarraxError(f"load {source}: a directory, but not a Minari dataset (no data/metadata.json)")
    suffix = path.suffix.lower()
    if suffix in (".hdf5", ".h5"):
        if (path.parent / "metadata.json").is_file() and path.name == "main_data.hdf5":
            return _load_minari(path.parent, source)
        return _load_d4rl_hdf5(path, source)
    if suffix == ".npz":
        return _load_npz(path, source)
    raise BarraxError(f"load {source}: unknown file type {suffix!r}; allowed: .hdf5, .h5, .npz or a Minari dataset")


def _read(group_id, name: bytes) -> np.ndarray:
    import h5py

    dset = h5py.h5d.open(group_id, name)
    out = np.empty(dset.shape, dtype=dset.dtype)
    if out.size:
        dset.read(h5py.h5s.ALL, h5py.h5s.ALL, out)
    return out


def _hdf5_episodes(path: Path, total: int):
    """Minari hdf5 episodes as (observations, actions, rewards, terminations, truncations, costs or None), fast."""
    import h5py

    with h5py.File(path, "r") as f:
        for i in range(total):
            name = f"episode_{i}".encode()
            if name not in f.id:
                raise KeyError(f"episode {i} of {total} is missing")
            gid = h5py.h5g.open(f.id, name)
            costs = None
            if b"infos" in gid:
                infos = h5py.h5g.open(gid, b"infos")  # keep a reference: a temporary id is closed before use
                if b"costs" in infos:
                    costs = _read(infos, b"costs")
            yield (*(_read(gid, key) for key in _EPISODE_KEYS), costs)


def _minari_episodes(data_path: Path, total: int):
    """Episodes of any Minari storage format, through Minari's own reader."""
    from minari.dataset.minari_storage import MinariStorage

    storage = MinariStorage.read(data_path)
    for ep in storage.get_episodes(range(total)):
        infos = ep.get("infos") or {}
        costs = infos.get("costs") if isinstance(infos, dict) else None
        yield (*(np.asarray(ep[k.decode()]) for k in _EPISODE_KEYS), None if costs is None else np.asarray(costs))


def _load_minari(data_path: Path, source) -> tuple[dict, dict]:
    where = f"load {source}"
    try:
        meta = json.loads((data_path / "metadata.json").read_text())
        fmt, total = meta["data_format"], int(meta["total_episodes"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise BarraxError(f"{where}: unreadable Minari metadata {data_path / 'metadata.json'}: {e!r}") from e
    for key in ("observation_space", "action_space"):
        try:
            kind = json.loads(meta[key]).get("type") if key in meta else "Box"
        except (TypeError, ValueError, AttributeError):
            kind = None
        if kind != "Box":
            raise BarraxError(
                f"{where}: the {key} is not a Box ({str(meta.get(key))[:80]}); only flat Box spaces become D4RL arrays"
            )
    if total < 1:
        raise BarraxError(f"{where}: the dataset has no episodes")
    rows: dict[str, list] = {k: [] for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")}
    cost_rows: list | None = []  # None once an episode has no costs
    try:
        import h5py  # noqa: F401
    except ImportError as e:
        raise BarraxError(f"{where}: reading Minari datasets needs h5py: pip install h5py (or minari[hdf5])") from e
    try:
        if fmt == "hdf5":
            episodes = _hdf5_episodes(data_path / "main_data.hdf5", total)
        else:
            episodes = _minari_episodes(data_path, total)
        for i, (obs, actions, rewards, terms, truncs, costs) in enumerate(episodes):
            n = len(rewards)
            if obs.ndim != 2 or len(obs) != n + 1 or len(actions) != n or len(terms) != n or len(truncs) != n:
                raise BarraxError(
                    f"{where}: episode {i} has {len(obs)} observations, {len(actions)} actions, {n} rewards, {len(terms)} "
                    f"terminations, {len(truncs)} truncations; expected steps + 1 observations and steps of the rest"
                )
            rows["observations"].append(obs[:-1])
            rows["next_observations"].append(obs[1:])
            rows["actions"].append(actions.reshape(n, -1))
            rows["rewards"].append(rewards)
            rows["terminals"].append(terms)
            rows["timeouts"].append(truncs)
            if costs is not None and cost_rows is not None and len(costs) in (n, n + 1):
                cost_rows.append(costs[len(costs) - n :])
            else:
                cost_rows = None
    except BarraxError:
        raise
    except Exception as e:  # h5py/Minari raise OSError, KeyError, ValueError, ... for damaged files
        raise BarraxError(f"{where}: damaged or unreadable Minari dataset at {data_path}: {e!r}") from e
    arrays = {k: np.concatenate(v) for k, v in rows.items()}
    if cost_rows is not None:
        arrays["costs"] = np.concatenate(cost_rows)
    arrays = check_arrays(arrays, where)
    if isinstance(meta.get("barrax"), dict):
        return arrays, meta["barrax"]
    info = {"source": str(source), "format": "minari", "dataset_id": meta.get("dataset_id")}
    try:
        info["env_id"] = json.loads(meta["env_spec"])["id"]
    except (KeyError, TypeError, ValueError):
        info["env_id"] = None
    return arrays, info


def _from_d4rl(raw: dict, source, fmt: str) -> tuple[dict, dict]:
    where = f"load {source}"
    info: dict[str, Any] = {"source": str(source), "format": fmt}
    if "next_observations" not in raw:
        flat = check_arrays({**raw, "next_observations": raw["observations"]}, where)
        ends = flat["terminals"] | flat["timeouts"]
        keep = ~ends
        keep[-1] = False
        if not keep.any():
            raise BarraxError(f"{where}: no next_observations, and no row has a known successor (every episode has 1 row)")
        nxt = np.empty_like(flat["observations"])
        nxt[:-1] = flat["observations"][1:]
        flat["next_observations"] = nxt
        flat["timeouts"][:-1] |= keep[:-1] & ends[1:]  # the new last row of an episode whose last row is dropped
        raw = {k: v[keep] for k, v in flat.items()}
        info["next_observations"] = "from the following row; each episode's last row dropped"
        info["dropped_rows"] = int((~keep).sum())
    return check_arrays(raw, where), info


def _pick(container, where: str) -> dict:
    keys = set(container.keys())
    missing = [k for k in REQUIRED_KEYS if k != "next_observations" and k not in keys]
    if missing:
        raise BarraxError(f"{where}: missing key(s) {', '.join(missing)}; found {', '.join(sorted(keys)) or 'none'}")
    return {k: np.asarray(container[k][()]) for k in REQUIRED_KEYS + OPTIONAL_KEYS if k in keys}


def _load_d4rl_hdf5(path: Path, source) -> tuple[dict, dict]:
    where = f"load {source}"
    try:
        import h5py
    except ImportError as e:
        raise BarraxError(f"{where}: reading .hdf5 files needs h5py: pip install h5py") from e
    try:
        with h5py.File(path, "r") as f:
            raw = _pick(f, where)
    except BarraxError:
        raise
    except Exception as e:  # truncated or corrupt files raise OSError (or KeyError, ValueError) from h5py
        raise BarraxError(f"{where}: not a readable HDF5 file (truncated or corrupt?): {e}") from e
    return _from_d4rl(raw, source, "d4rl-hdf5")


def _load_npz(path: Path, source) -> tuple[dict, dict]:
    where = f"load {source}"
    try:
        with np.load(path, allow_pickle=False) as f:
            raw = _pick(f, where)
    except BarraxError:
        raise
    except Exception as e:  # BadZipFile, OSError, ValueError (pickled objects), EOFError
        raise BarraxError(f"{where}: not a readable .npz file (truncated or corrupt?): {e}") from e
    return _from_d4rl(raw, source, "npz")


__all__ = ["OPTIONAL_KEYS", "REQUIRED_KEYS", "check_arrays", "check_id", "concat", "data_dir", "load", "save"]
