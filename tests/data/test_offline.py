"""Offline dataset storage: Minari round trips, atomic writes, D4RL .hdf5/.npz files, and clear errors for bad input."""

import json
import os

import h5py
import numpy as np
import pytest

from barrax import BarraxError
from barrax.data import check_arrays, concat, data_dir, load, offline, save


def _arrays(n=40, obs_dim=4, act_dim=2, seed=0, costs=True, ends=((9, "t"), (19, "o"), (29, "t"))):
    """Consistent episodes (next_obs[i] == obs[i+1] inside an episode); the last episode is cut (no flag)."""
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((n + 1, obs_dim)).astype(np.float32)
    data = {
        "observations": obs[:-1].copy(),
        "actions": rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
        "rewards": rng.standard_normal(n).astype(np.float32),
        "next_observations": obs[1:].copy(),
        "terminals": np.zeros(n, bool),
        "timeouts": np.zeros(n, bool),
    }
    for row, kind in ends:
        data["terminals" if kind == "t" else "timeouts"][row] = True
        if row + 1 < n:
            data["observations"][row + 1] = rng.standard_normal(obs_dim)  # a reset
    if costs:
        data["costs"] = data["terminals"].astype(np.float32)
    return data


def _assert_equal(a, b):
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k].dtype == b[k].dtype, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_round_trip_is_exact_and_keeps_metadata(tmp_path):
    data = _arrays()
    data["next_observations"][4] += 1.0  # not the next row's obs: must still round-trip exactly
    data["observations"][7, 0] = -0.0  # bitwise, not just ==
    meta = {"policy": "sac", "return": np.float32(1234.5), "kind": "medium", "seed": 3, "steps": 40, "violations": 2}
    path = save("barrax/test-medium-v0", data, env_id=None, metadata=meta, root=tmp_path)
    assert path == tmp_path / "barrax" / "test-medium-v0"
    assert (path / "data" / "main_data.hdf5").is_file() and (path / "data" / "metadata.json").is_file()
    back, meta_back = load("barrax/test-medium-v0", root=tmp_path)
    _assert_equal(data, back)
    assert np.signbit(back["observations"][7, 0])
    assert meta_back == {**meta, "return": 1234.5}
    # and the same through the other kinds of source: the directory, its data/ and its main_data.hdf5
    for source in (path, path / "data", path / "data" / "main_data.hdf5", str(path)):
        _assert_equal(data, load(source)[0])


def test_round_trip_without_costs_and_one_row(tmp_path):
    data = _arrays(n=1, ends=(), costs=False)
    save("one-v1", data, root=tmp_path)
    _assert_equal(data, load("one-v1", root=tmp_path)[0])


def test_minari_opens_what_we_wrote(tmp_path, monkeypatch):
    import minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    data = _arrays(n=30, obs_dim=11, act_dim=3, ends=((9, "t"), (19, "o")))
    save("barrax/hopper-test-v0", data, env_id="Hopper-v5", metadata={"kind": "random"}, root=tmp_path)
    ds = minari.load_dataset("barrax/hopper-test-v0")
    assert ds.total_steps == 30 and ds.total_episodes == 3
    assert ds.env_spec.id == "Hopper-v5"
    assert ds.storage.metadata["barrax"] == {"kind": "random"}
    episodes = list(ds.iterate_episodes())
    np.testing.assert_array_equal(
        episodes[0].observations, np.concatenate([data["observations"][:10], data["next_observations"][9:10]])
    )
    np.testing.assert_array_equal(np.concatenate([e.actions for e in episodes]), data["actions"])
    np.testing.assert_array_equal(np.concatenate([e.terminations for e in episodes]), data["terminals"])
    np.testing.assert_array_equal(np.concatenate([e.truncations for e in episodes]), data["timeouts"])
    np.testing.assert_array_equal(episodes[1].infos["costs"][1:], data["costs"][10:20])
    assert "barrax/hopper-test-v0" in minari.list_local_datasets()


def test_load_reads_datasets_written_by_minari_itself(tmp_path, monkeypatch):
    """A dataset in Minari's local storage (as `minari download` leaves it), by id and by path."""
    import minari
    from minari.data_collector import EpisodeBuffer

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    data = _arrays(n=30, obs_dim=11, act_dim=3, costs=False, ends=((9, "t"), (19, "o"), (29, "o")))
    buffers = [
        EpisodeBuffer(
            observations=np.concatenate([data["observations"][s : s + 10], data["next_observations"][s + 9 : s + 10]]),
            actions=data["actions"][s : s + 10],
            rewards=data["rewards"][s : s + 10].astype(np.float64),  # Minari's official datasets store float64
            terminations=data["terminals"][s : s + 10],
            truncations=data["timeouts"][s : s + 10],
        )
        for s in (0, 10, 20)
    ]
    with pytest.warns(UserWarning):  # Minari warns about the missing author, description, ...
        minari.create_dataset_from_buffers("mujoco/hopper/fake-v0", buffers, env="Hopper-v5")
    back, meta = load("mujoco/hopper/fake-v0", root=tmp_path / "barrax-empty")
    _assert_equal(data, back)
    assert meta["format"] == "minari" and meta["env_id"] == "Hopper-v5" and meta["dataset_id"] == "mujoco/hopper/fake-v0"
    _assert_equal(data, load(tmp_path / "minari" / "mujoco" / "hopper" / "fake-v0")[0])


def test_a_failed_write_leaves_no_dataset_and_keeps_the_old_one(tmp_path, monkeypatch):
    old = _arrays(seed=1)
    save("barrax/x-v0", old, metadata={"v": "old"}, root=tmp_path)
    real = offline._write_episodes

    def crash(path, arrays):
        real(path, {k: v[:5] for k, v in arrays.items()})  # half written, then the machine "dies"
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(offline, "_write_episodes", crash)
    with pytest.raises(RuntimeError, match="disk on fire"):
        save("barrax/y-v0", _arrays(seed=2), root=tmp_path)
    with pytest.raises(RuntimeError, match="disk on fire"):
        save("barrax/x-v0", _arrays(seed=2), metadata={"v": "new"}, root=tmp_path, overwrite=True)
    assert sorted(os.listdir(tmp_path / "barrax")) == ["namespace_metadata.json", "x-v0"]  # no y-v0, no temp dirs
    back, meta = load("barrax/x-v0", root=tmp_path)
    _assert_equal(old, back)
    assert meta == {"v": "old"}


def test_overwrite_is_refused_unless_asked(tmp_path):
    save("barrax/x-v0", _arrays(seed=1), root=tmp_path)
    with pytest.raises(BarraxError, match="already exists.*overwrite=True"):
        save("barrax/x-v0", _arrays(seed=2), root=tmp_path)
    new = _arrays(seed=2)
    save("barrax/x-v0", new, metadata={"v": 2}, root=tmp_path, overwrite=True)
    back, meta = load("barrax/x-v0", root=tmp_path)
    _assert_equal(new, back)
    assert meta == {"v": 2}
    assert sorted(os.listdir(tmp_path / "barrax")) == ["namespace_metadata.json", "x-v0"]
    (tmp_path / "barrax" / "notadataset-v0").mkdir()
    with pytest.raises(BarraxError, match="not a Minari dataset"):
        save("barrax/notadataset-v0", new, root=tmp_path, overwrite=True)


def _write_d4rl(path, data, skip=()):
    with h5py.File(path, "w") as f:
        for k, v in data.items():
            if k not in skip:
                f[k] = v
        f["infos/qpos"] = np.zeros((len(data["rewards"]), 6))  # D4RL files carry extra groups
        f["metadata/policy"] = "sac"


def test_d4rl_hdf5_and_npz_files(tmp_path):
    data = _arrays()
    _write_d4rl(tmp_path / "d.hdf5", {**data, "rewards": data["rewards"].astype(np.float64)})
    back, meta = load(tmp_path / "d.hdf5")
    _assert_equal(data, back)
    assert meta == {"source": str(tmp_path / "d.hdf5"), "format": "d4rl-hdf5"}
    np.savez(tmp_path / "d.npz", **data)
    _assert_equal(data, load(str(tmp_path / "d.npz"))[0])


@pytest.mark.parametrize("suffix", ["hdf5", "npz"])
def test_files_without_next_observations_drop_each_episodes_last_row(tmp_path, suffix):
    data = _arrays(n=9, costs=False, ends=((3, "o"), (6, "t")))  # episodes 0-3 (timeout), 4-6 (terminal), 7-8 (cut)
    path = tmp_path / f"d.{suffix}"
    raw = {k: v for k, v in data.items() if k != "next_observations"}
    _write_d4rl(path, raw) if suffix == "hdf5" else np.savez(path, **raw)
    back, meta = load(path)
    rows = [0, 1, 2, 4, 5, 7]
    np.testing.assert_array_equal(back["observations"], data["observations"][rows])
    np.testing.assert_array_equal(back["next_observations"], data["observations"][[r + 1 for r in rows]])
    np.testing.assert_array_equal(back["rewards"], data["rewards"][rows])
    assert not back["terminals"].any()
    np.testing.assert_array_equal(back["timeouts"], [False, False, True, False, True, False])
    assert meta["dropped_rows"] == 3


def test_damaged_files_give_clear_errors(tmp_path):
    data = _arrays(n=2000)
    _write_d4rl(tmp_path / "cut.hdf5", data)
    raw = (tmp_path / "cut.hdf5").read_bytes()
    (tmp_path / "cut.hdf5").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(BarraxError, match=r"cut\.hdf5.*(truncated or corrupt|missing)"):
        load(tmp_path / "cut.hdf5")
    np.savez(tmp_path / "cut.npz", **data)
    raw = (tmp_path / "cut.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(BarraxError, match=r"cut\.npz.*truncated or corrupt"):
        load(tmp_path / "cut.npz")
    # a Minari dataset whose main_data.hdf5 was cut in half
    path = save("barrax/cut-v0", data, root=tmp_path)
    main = path / "data" / "main_data.hdf5"
    main.write_bytes(main.read_bytes()[: main.stat().st_size // 2])
    with pytest.raises(BarraxError, match=r"barrax/cut-v0.*damaged or unreadable"):
        load("barrax/cut-v0", root=tmp_path)
    (path / "data" / "metadata.json").write_text("{not json")
    with pytest.raises(BarraxError, match="unreadable Minari metadata"):
        load(path)


def test_missing_keys_nan_and_bad_files(tmp_path):
    data = _arrays()
    _write_d4rl(tmp_path / "norew.hdf5", data, skip=("rewards",))
    with pytest.raises(BarraxError, match=r"norew\.hdf5.*missing key\(s\) rewards; found"):
        load(tmp_path / "norew.hdf5")
    np.savez(tmp_path / "nan.npz", **{**data, "rewards": np.where(np.arange(40) == 7, np.nan, data["rewards"])})
    with pytest.raises(BarraxError, match=r"nan\.npz: rewards has a non-finite value .* at row 7"):
        load(tmp_path / "nan.npz")
    (tmp_path / "d.csv").write_text("1,2")
    with pytest.raises(BarraxError, match="unknown file type '.csv'"):
        load(tmp_path / "d.csv")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BarraxError, match="not a Minari dataset"):
        load(tmp_path / "empty")
    with pytest.raises(BarraxError, match="no such file"):
        load(tmp_path / "nope.hdf5")


def test_unknown_id_says_where_it_looked(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    with pytest.raises(BarraxError, match="unknown dataset 'barrax/none-v0'") as err:
        load("barrax/none-v0", root=tmp_path / "mine")
    message = str(err.value)
    assert str(tmp_path / "mine" / "barrax" / "none-v0") in message and str(tmp_path / "minari" / "barrax" / "none-v0") in message


@pytest.mark.parametrize(
    "bad", ["hopper", "barrax/hopper", "barrax/hopper-vx", "../hopper-v0", "a//b-v0", "a b-v0", "/abs-v0", 3]
)
def test_bad_dataset_ids_are_refused(tmp_path, bad):
    with pytest.raises(BarraxError, match="bad dataset id"):
        save(bad, _arrays(), root=tmp_path)
    assert not any(tmp_path.iterdir())


def test_check_arrays_validates_and_casts():
    data = _arrays(costs=False)
    out = check_arrays(
        {**data, "observations": data["observations"].astype(np.float64), "terminals": data["terminals"].astype(np.float32)},
        "here",
    )
    assert out["observations"].dtype == np.float32 and out["terminals"].dtype == bool
    cases = [
        ({k: v for k, v in data.items() if k != "timeouts"}, "here: missing key\\(s\\) timeouts"),
        ({**data, "extra": data["rewards"]}, "here: unknown key\\(s\\) extra"),
        ({**data, "rewards": data["rewards"][:, None]}, r"here: rewards has shape \(40, 1\); expected \(N,\)"),
        ({**data, "actions": data["actions"][:, 0]}, r"actions has shape \(40,\); expected \(N, act_dim\)"),
        ({**data, "next_observations": data["next_observations"][:, :3]}, "next_observations has shape .* expected the shape"),
        ({**data, "rewards": data["rewards"][:39]}, "different lengths"),
        ({**data, "terminals": np.full(40, 2)}, "terminals must be booleans"),
        ({**data, "observations": np.full((40, 4), 1e300)}, "observations has a non-finite value"),
        ({**data, "actions": np.array([["a", "b"]] * 40)}, "actions has dtype <U1; expected numbers"),
        ({k: v[:0] for k, v in data.items()}, "empty"),
        ([1, 2], "a dataset is a dict"),
    ]
    for arrays, message in cases:
        with pytest.raises(BarraxError, match=message):
            check_arrays(arrays, "here")


def test_concat_checks_dims_and_separates_parts():
    a, b = _arrays(n=12, ends=((5, "t"),)), _arrays(n=8, seed=1, ends=((3, "o"),))
    out = concat([a, b])
    assert len(out["rewards"]) == 20
    np.testing.assert_array_equal(out["observations"][12:], b["observations"])
    assert out["timeouts"][11] and not out["terminals"][11]  # a's cut last episode ends at the joint
    assert not a["timeouts"][11]  # inputs are not modified
    with pytest.raises(BarraxError, match="obs_dim 4, act_dim 2.*obs_dim 5, act_dim 2"):
        concat([a, _arrays(obs_dim=5)])
    with pytest.raises(BarraxError, match=r"parts \[1\] have no costs"):
        concat([a, _arrays(costs=False)])
    with pytest.raises(BarraxError, match="non-empty list"):
        concat([])


def test_env_id_is_checked(tmp_path):
    with pytest.raises(BarraxError, match="'NoSuchEnv-v9' is not a gymnasium env"):
        save("x-v0", _arrays(), env_id="NoSuchEnv-v9", root=tmp_path)
    with pytest.raises(BarraxError, match=r"Hopper-v5's observation/action shapes are \(\(11,\), \(3,\)\)"):
        save("x-v0", _arrays(), env_id="Hopper-v5", root=tmp_path)
    with pytest.raises(BarraxError, match="JSON-serializable"):
        save("x-v0", _arrays(), metadata={"f": object()}, root=tmp_path)
    assert not (tmp_path / "x-v0").exists()


def test_data_dir(monkeypatch, tmp_path):
    monkeypatch.setenv("BARRAX_DATA", str(tmp_path / "d"))
    assert data_dir() == tmp_path / "d"
    monkeypatch.delenv("BARRAX_DATA")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    assert data_dir() == tmp_path / "cache" / "barrax" / "data"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert data_dir() == __import__("pathlib").Path.home() / ".cache" / "barrax" / "data"


def test_save_uses_data_dir_by_default(monkeypatch, tmp_path):
    monkeypatch.setenv("BARRAX_DATA", str(tmp_path))
    save("barrax/default-v0", _arrays(), metadata={"a": [1, 2]})
    meta = json.loads((tmp_path / "barrax" / "default-v0" / "data" / "metadata.json").read_text())
    assert meta["dataset_id"] == "barrax/default-v0" and meta["total_steps"] == 40 and meta["barrax"] == {"a": [1, 2]}
    assert load("barrax/default-v0")[1] == {"a": [1, 2]}
