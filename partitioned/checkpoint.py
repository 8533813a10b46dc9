"""Run checkpoints: everything the time loop needs to continue a run bit for bit.

A run directory holds ``checkpoint.json`` (the manifest: step, time, the
validated config and what its user gave, :func:`resumable_raw`, process
count, file name, size and SHA-256) and
``checkpoints/step_<k>.h5`` (the state after ``k`` completed steps):

* ``subsolvers/<name>``: each subsolver's :meth:`~subsolvers.base.Subsolver.save_checkpoint`
  (matched by dof labels and coordinates on load, so a mesh or dt mismatch is
  named by the subsolver);
* ``coupler``: the partitioned scheme's ``state_dict()``: what every process
  holds alike pickled once (``state``), and each process's interface rows
  (secant pairs, Krylov stores, interface data: the arrays marked
  :func:`couplers.state.rows`) as ``rank<r>/rows<i>`` with their entries'
  ``label`` (field, component) and ``coordinates``, so that a run on another
  partition or number of processes finds its entries again;
* attribute ``state``: JSON of the absorption valve's state and the time
  loop's bookkeeping (iterations per step, wall time per participant).

The file is written under a temporary name (straight to disk: the coupler
state can be GBs, so it is never copied into an in-memory file), synced and
renamed; the manifest is replaced after it, and only then is the older file
removed: a run killed at any moment leaves a manifest that points to a
complete file.
A checkpoint is trusted like code (the coupler state is a pickle).
"""
from __future__ import annotations

import copy
import hashlib
import io
import json
import os
import pickle
from contextlib import nullcontext
from pathlib import Path

import numpy as np

from couplers.state import join_rows, leaves, split_refs, split_rows
from foundation.dof_matching import match_labelled_points

MANIFEST = "checkpoint.json"
FORMAT = 2
#: config keys a resumed run may change: they do not alter the steps already done
#: (protocol.max_cycles sets a physiological run's end time, as time.end_time others')
RESUMABLE_CHANGES = ("time.end_time", "time.cycles", "output.directory", "output.field_interval",
                     "output.checkpoint_interval", "protocol.max_cycles")


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, corrupt or does not match the run
    (the message names what and where)."""


def storable_config(cfg: dict) -> dict:
    """The validated config without its bookkeeping keys (``_source``, ...)."""
    return {k: copy.deepcopy(v) for k, v in cfg.items() if not k.startswith("_")}


def resumable_raw(cfg: dict) -> dict | None:
    """What the user gave (file and ``--set`` overrides, before defaults:
    ``cfg["_raw"]``, kept by :func:`~partitioned.config.load_config`) if it
    still validates to ``cfg``; else None (a config changed after loading).
    A validated config holds every default, also of keys that validation
    refuses when given (e.g. ``[solver.loose]`` of a strongly coupled run),
    so ``--resume DIR`` validates this, not the stored config, again."""
    from partitioned.config import ConfigError, validate
    raw = cfg.get("_raw")
    if raw is None:
        return None
    try:
        json.dumps(raw)   # into checkpoint.json (a TOML date would not go)
        if config_differences(storable_config(validate(copy.deepcopy(raw))), cfg):
            return None
    except (ConfigError, TypeError, ValueError):
        return None
    return raw


def stored_config(manifest: dict, overrides=()) -> dict:
    """The validated config of the checkpointed run, with ``overrides`` (of the
    keys a resume may change): from what its user gave where the manifest
    holds it, else from the stored config itself."""
    from partitioned.config import load_config
    return load_config(raw=manifest.get("raw") or manifest["config"], overrides=overrides)


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_differences(stored: dict, cfg: dict) -> list[str]:
    """``key: stored vs here`` for every key that differs and that a resumed
    run may not change (NaN equals NaN). A key the checkpoint does not hold
    (one the schema gained after it was written, e.g. a generator's dimension
    of a checkpoint that stored only the overrides) matches its default."""
    from partitioned.config import schema_default
    a, b = _flatten(storable_config(stored)), _flatten(storable_config(cfg))

    def same(x, y):
        return json.dumps(x, sort_keys=True) == json.dumps(y, sort_keys=True)

    def stored_value(key) -> str:
        if key in a:
            return repr(a[key])
        try:
            return f"absent (the default {schema_default(key, cfg)!r})"
        except KeyError:
            return "absent"
    diffs = []
    for key in sorted(set(a) | set(b)):
        if key.startswith(RESUMABLE_CHANGES):
            continue
        if key not in a and key in b:
            try:
                if same(b[key], schema_default(key, cfg)):
                    continue
            except KeyError:   # no default: a difference
                pass
        if a.get(key) == {} and key not in b and any(k.startswith(f"{key}.") for k in b):
            continue   # an empty section there, its keys here: each compared above
        if not same(a.get(key), b.get(key)):
            diffs.append(f"{key} = {stored_value(key)} in the checkpoint, "
                         f"{repr(b[key]) if key in b else 'absent'} here")
    return diffs


def read_manifest(outdir: Path) -> dict:
    """The manifest of the run in ``outdir``; CheckpointError if there is none
    or it is unreadable."""
    path = Path(outdir) / MANIFEST
    if not path.exists():
        raise CheckpointError(f"no checkpoint in {outdir}/ ({MANIFEST} is missing): nothing to "
                              "resume (checkpoints are written every output.checkpoint_interval "
                              "steps)")
    try:
        manifest = json.loads(path.read_text())
        for key in ("format", "step", "time", "file", "sha256", "bytes", "config", "processes"):
            manifest[key]  # noqa: B018  (KeyError below)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{path} is unreadable or incomplete (corrupt?): {exc}") from exc
    if manifest["format"] != FORMAT:
        raise CheckpointError(f"{path}: checkpoint format {manifest['format']!r}, this version "
                              f"reads format {FORMAT}")
    return manifest


def annotate(outdir: Path, key: str, value, comm):
    """Add ``key: value`` (JSON) to the manifest of the run in ``outdir``:
    what a caller derived from the state the manifest points to (the seed's
    protocol: the periodic state's valve threshold and ICP baseline, under
    ``"periodic state"``). Rank 0 replaces the manifest atomically; collective.
    The next checkpoint's manifest starts without it."""
    err = None
    if comm.rank == 0:
        try:
            manifest = read_manifest(outdir)
            manifest[key] = value
            tmp = Path(outdir) / (MANIFEST + ".tmp")
            tmp.write_text(json.dumps(manifest, indent=1))
            os.replace(tmp, Path(outdir) / MANIFEST)
        except (OSError, CheckpointError) as exc:
            err = CheckpointError(f"could not add {key!r} to {outdir}/{MANIFEST}: {exc}")
    _bcast_error(comm, err)


def check_resumable(manifest: dict, cfg: dict, outdir: Path):
    """CheckpointError naming every config key in which ``cfg`` differs from
    the checkpointed run (scene, mesh, dt, physics, solver ...)."""
    diffs = config_differences(manifest["config"], cfg)
    if diffs:
        raise CheckpointError(f"the checkpoint in {outdir}/ (scene {manifest['config']['scene']['name']!r}, "
                              f"step {manifest['step']}) does not match this run's configuration: "
                              + "; ".join(diffs))


def _bcast_error(comm, err):
    err = comm.bcast(err, root=0)
    if err is not None:
        raise err


#: bytes per message when a rank's coupler state is sent to rank 0 (MPI counts are ints)
_CHUNK = 1 << 28


def _split_coupler_state(comm, state: dict):
    """A scheme's ``state_dict()`` -> (pickle of what every rank holds alike,
    this rank's interface-row arrays). Collective; RuntimeError on every rank
    if the rest is not alike (an array over the entries left unmarked)."""
    skeleton, arrays = split_rows(state)
    blob = pickle.dumps(skeleton, protocol=pickle.HIGHEST_PROTOCOL)
    if len(set(comm.allgather(hashlib.sha256(blob).digest()))) > 1:
        raise RuntimeError("the coupler's state differs between the ranks outside its interface "
                           f"rows, at {', '.join(_differing_leaves(comm, skeleton))}: a value "
                           "that is not alike on every rank (an array over the interface "
                           "entries not marked as couplers.state.rows, or a rank's own timing)")
    return blob, arrays


def _differing_leaves(comm, skeleton) -> list[str]:
    """The paths of the skeleton's leaves that are not alike on every rank
    (collective; the whole skeleton where its very shape differs)."""
    digests = {path: hashlib.sha256(pickle.dumps(v, protocol=pickle.HIGHEST_PROTOCOL)).digest()
               for path, v in leaves(skeleton)}
    every = comm.allgather(digests)
    paths = sorted({p for d in every for p in d if len({e.get(p) for e in every}) > 1})
    return paths or ["(the state as a whole)"]


def _save_coupler(comm, group, blob: bytes, arrays: list, keys):
    """Write a scheme's state (:func:`_split_coupler_state`) into ``group``
    (rank 0; ignored elsewhere). Collective. ``blob`` once, as ``state``;
    each rank's interface rows go to ``rank<r>/rows<i>``, beside the
    entries' ``label`` and ``coordinates`` (``keys``), sent to rank 0 in slabs
    of at most ``_CHUNK`` bytes and written as they arrive. An OSError of
    rank 0 is raised after the collective part."""
    labels, coords = keys
    mine = {"label": np.asarray(labels, dtype=np.int32), "coordinates": np.asarray(coords)}
    mine.update({f"rows{i}": a for i, a in enumerate(arrays)})
    err = None

    def write(action):   # rank 0: after a failed write (or none possible), receive and drop
        nonlocal err
        if err is None and group is not None:
            try:
                return action()
            except OSError as exc:
                err = exc
        return None

    if comm.rank == 0:
        write(lambda: group.create_dataset("state", data=np.frombuffer(blob, dtype=np.uint8)))
        write(lambda: group.attrs.__setitem__("ranks", comm.size))
    for r in range(comm.size):
        if comm.rank not in (0, r):
            continue
        meta = {n: (a.shape, a.dtype.str, a.ndim > 1 and a.flags.f_contiguous
                    and not a.flags.c_contiguous) for n, a in mine.items()}
        if r != 0:
            if comm.rank == r:
                comm.send(meta, dest=0, tag=10)
            else:
                meta = comm.recv(source=r, tag=10)
        for name, (shape, dtype, fortran) in meta.items():
            ds = None
            if comm.rank == 0:
                ds = write(lambda: group.create_dataset(f"rank{r}/{name}", shape, dtype=dtype))
                if ds is not None:
                    write(lambda: ds.attrs.__setitem__("fortran", bool(fortran)))
            row_bytes = np.dtype(dtype).itemsize * int(np.prod(shape[1:], dtype=np.int64))
            per = max(1, _CHUNK // max(1, row_bytes))
            for i0 in range(0, shape[0] if row_bytes else 0, per):
                i1 = min(shape[0], i0 + per)
                if comm.rank == r:
                    slab = np.ascontiguousarray(mine[name][i0:i1])
                    if r != 0:
                        comm.Send(slab, dest=0, tag=11)
                else:
                    slab = np.empty((i1 - i0,) + tuple(shape[1:]), dtype=dtype)
                    comm.Recv(slab, source=r, tag=11)
                if comm.rank == 0 and ds is not None:
                    write(lambda: ds.__setitem__(slice(i0, i1), slab))
    if err is not None:
        raise err


def _load_coupler(comm, f, path: Path, keys, where: str) -> dict:
    """A scheme's state for this rank from the checkpoint's ``coupler`` group
    (``f``: the open file on rank 0): its entries found again among the stored
    ones by label and coordinates (any partition, any number of processes),
    their rows read by each rank from ``path`` in slabs. Collective;
    CheckpointError on every rank if it does not fit."""
    import h5py
    parts = comm.gather(keys, root=0)
    plan, orders, err = None, None, None
    if comm.rank == 0:
        try:
            if "coupler" not in f:
                raise CheckpointError(f"checkpoint {where} was written by a monolithic run: it "
                                      "holds no coupler state")
            g = f["coupler"]
            skeleton = pickle.loads(bytes(np.asarray(g["state"])))
            stored = range(int(g.attrs["ranks"]))
            counts = [g[f"rank{s}/label"].shape[0] for s in stored]
            order = match_labelled_points(
                np.concatenate([np.asarray(g[f"rank{s}/label"]) for s in stored]),
                np.concatenate([np.asarray(g[f"rank{s}/coordinates"]) for s in stored]),
                np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
                "the coupler state")
            big = int(np.argmax(counts))   # an empty rank's arrays are C and F contiguous
            arrays = [(ref, g[f"rank{big}/rows{ref.index}"].shape[1:],
                       bool(g[f"rank{big}/rows{ref.index}"].attrs["fortran"]))
                      for ref in split_refs(skeleton)]
            plan = (skeleton, np.cumsum([0] + counts), arrays, order)
            bounds = np.cumsum([0] + [len(p[0]) for p in parts])
            orders = [order[a:b] for a, b in zip(bounds[:-1], bounds[1:])]
        except CheckpointError as exc:
            err = exc
        except (KeyError, ValueError, OSError, pickle.UnpicklingError) as exc:
            err = CheckpointError(f"checkpoint {where}: the coupler state does not fit this "
                                  f"run or is incomplete: {exc}")
    _bcast_error(comm, err)
    skeleton, offsets, arrays, order = comm.bcast(plan, root=0)
    src = comm.scatter(orders, root=0)          # stored global index of each entry here
    owner = np.searchsorted(offsets, src, side="right") - 1
    mine = {}
    h = f if comm.rank == 0 else h5py.File(path, "r")
    try:
        for ref, trailing, fortran in arrays:
            out = np.empty((src.size,) + tuple(trailing), order="F" if fortran else "C")
            row_bytes = out.itemsize * int(np.prod(trailing, dtype=np.int64))
            per = max(1, _CHUNK // max(1, row_bytes))
            for s in np.unique(owner):
                sel = np.flatnonzero(owner == s)
                j = src[sel] - offsets[s]
                ds = h[f"coupler/rank{s}/rows{ref.index}"]
                for a in range(int(j.min()), int(j.max()) + 1, per):
                    hit = (j >= a) & (j < a + per)
                    if hit.any():
                        out[sel[hit]] = ds[a:min(a + per, ds.shape[0])][j[hit] - a]
            if ref.columns_too:        # columns: the stored global order -> this run's
                out = np.asarray(out[:, order], order="F" if fortran else "C")
            mine[ref.index] = out
    finally:
        if h is not f:
            h.close()
    return join_rows(skeleton, [mine[i] for i in sorted(mine)])


def save(outdir: Path, cfg: dict, problem, solver, step: int, time: float, loop_state: dict) -> Path:
    """Write the checkpoint after ``step`` completed steps at ``time`` [s].
    Collective; rank 0 writes, straight into a temporary file: the coupler's
    state (interface Newton's Krylov store: GBs in 3D) is held once on its
    own rank and sent to rank 0 one rank at a time, in slabs, never
    gathered, pickled whole or copied into an in-memory file. An OSError (disk full, ...)
    on rank 0 is kept while the collective part goes on, then raised on
    every rank; the previous checkpoint then stays valid."""
    import h5py
    comm = problem.comm
    outdir = Path(outdir)
    path = outdir / "checkpoints" / f"step_{step:06d}.h5"
    tmp = path.with_name(path.name + ".tmp")
    f, real, err = None, None, None
    scheme = getattr(solver, "scheme", None)
    if scheme is not None:   # checked before anything is written
        blob, arrays = _split_coupler_state(comm, scheme.state_dict())

    def sink():  # rank 0 after a failed write: takes the data so the collectives go on
        return h5py.File(io.BytesIO(), "w")

    def group(name):
        nonlocal f, err
        try:
            return f.require_group(name)
        except OSError as exc:
            err, f = err or exc, sink()
            return f.require_group(name)

    if comm.rank == 0:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            f = real = h5py.File(tmp, "w")
        except OSError as exc:
            err, f = exc, sink()
    # the run's subsolver states, then any other the solver keeps (a loose
    # scheme's prediction), each put in the subsolvers while it is written
    states = {"": nullcontext, **getattr(solver, "extra_states", dict)()}
    for prefix, inside in states.items():
        with inside():
            for name, sub in problem.subsolvers.items():
                g = group(f"{prefix}{'/' if prefix else ''}subsolvers/{name}") if comm.rank == 0 else None
                try:
                    sub.save_checkpoint(g)
                except OSError as exc:  # rank 0's write, after the subsolver's gather
                    err, f = err or exc, sink()
    if scheme is not None:
        # after a failed write rank 0 receives the coupler's rows and drops them
        coupler = group("coupler") if comm.rank == 0 and err is None else None
        try:
            _save_coupler(comm, coupler, blob, arrays, solver.interface_keys())
        except OSError as exc:   # rank 0's writes; the collective part went on
            err = err or exc
    if comm.rank == 0:
        try:
            if err is not None:
                raise err
            valve = problem.valve.state_dict() if problem.valve is not None else None
            f.attrs["state"] = json.dumps({"step": step, "time": time, "valve": valve, **loop_state})
            f.close()
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
            size, digest = _size_and_hash(tmp)
            os.replace(tmp, path)
            manifest = {"format": FORMAT, "step": step, "time": time,
                        "file": path.relative_to(outdir).as_posix(),
                        "bytes": size, "sha256": digest,
                        "processes": comm.size, "solver": cfg["solver"]["kind"],
                        "config": storable_config(cfg), "raw": resumable_raw(cfg)}
            mtmp = outdir / (MANIFEST + ".tmp")
            mtmp.write_text(json.dumps(manifest, indent=1))
            os.replace(mtmp, outdir / MANIFEST)
            for old in path.parent.glob("step_*.h5"):
                if old != path:
                    old.unlink()
        except OSError as exc:
            err = exc
            for h in (f, real):
                try:
                    h.close()
                except Exception:  # noqa: BLE001  (already closed or never opened)
                    pass
            tmp.unlink(missing_ok=True)
    _bcast_error(comm, err)
    return path


def _size_and_hash(path: Path) -> tuple[int, str]:
    h, size = hashlib.sha256(), 0
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 24):
            h.update(chunk)
            size += len(chunk)
    return size, h.hexdigest()


def _verified(outdir: Path, manifest: dict) -> Path:
    """The checkpoint file, checked against the manifest's size and SHA-256
    (read in chunks, never whole)."""
    path = Path(outdir) / manifest["file"]
    try:
        size, digest = _size_and_hash(path)
    except OSError as exc:
        raise CheckpointError(f"checkpoint file {path} is unreadable: {exc}") from exc
    if size != manifest["bytes"]:
        raise CheckpointError(f"checkpoint file {path} is truncated or was changed: {size} "
                              f"bytes, the manifest records {manifest['bytes']}")
    if digest != manifest["sha256"]:
        raise CheckpointError(f"checkpoint file {path} is corrupt: its SHA-256 differs from the "
                              "one recorded when it was written")
    return path


def verify(outdir: Path, manifest: dict, comm):
    """CheckpointError (on every rank) if the checkpoint file is missing,
    truncated or corrupt: checked before any meshing."""
    err = None
    if comm.rank == 0:
        try:
            _verified(outdir, manifest)
        except CheckpointError as exc:
            err = exc
    _bcast_error(comm, err)


def _open(outdir: Path, manifest: dict, comm):
    """Rank 0: the verified checkpoint as an open h5py File (others: None)."""
    err, f = None, None
    if comm.rank == 0:
        try:
            import h5py
            f = h5py.File(_verified(outdir, manifest), "r")
        except CheckpointError as exc:
            err = exc
        except OSError as exc:  # h5py refuses it although the hash matched
            err = CheckpointError(f"checkpoint {outdir}/{manifest['file']} is not an HDF5 file: {exc}")
    _bcast_error(comm, err)
    return f


def _load_subsolvers(f, problem, where: str):
    """Every subsolver's state; CheckpointError naming the subsolver and the
    mismatch (mesh, dt, mode, missing group)."""
    comm = problem.comm
    missing = None
    if comm.rank == 0:
        missing = [n for n in problem.subsolvers if f"subsolvers/{n}" not in f]
    missing = comm.bcast(missing, root=0)
    if missing:
        raise CheckpointError(f"checkpoint {where} holds no state of the subsolver(s) {missing}")
    for name, sub in problem.subsolvers.items():
        try:
            sub.load_checkpoint(f[f"subsolvers/{name}"] if f is not None else None)
        except ValueError as exc:
            raise CheckpointError(f"checkpoint {where}: {exc}") from exc


def load(outdir: Path, manifest: dict, problem, solver) -> dict:
    """Restore subsolvers, coupler and valve from the run's checkpoint (written
    on any number of processes); returns the loop state saved with it (step,
    time, iterations, ...). Collective."""
    comm = problem.comm
    where = f"{outdir}/{manifest['file']}"
    scheme = getattr(solver, "scheme", None)
    f = _open(outdir, manifest, comm)
    state, err = None, None
    try:
        _load_subsolvers(f, problem, where)
        for prefix, inside in getattr(solver, "extra_states", dict)().items():
            if comm.bcast(f is not None and prefix not in f, root=0):
                raise CheckpointError(f"checkpoint {where} holds no {prefix} state of the "
                                      "subsolvers (written by a run without it)")
            with inside():
                _load_subsolvers(f[prefix] if f is not None else None, problem, where)
        if comm.rank == 0:
            try:
                state = json.loads(f.attrs["state"])
            except (KeyError, ValueError) as exc:
                err = CheckpointError(f"checkpoint {where} is incomplete: {exc}")
        _bcast_error(comm, err)
        if scheme is not None:
            coupler = _load_coupler(comm, f, Path(outdir) / manifest["file"],
                                    solver.interface_keys(), where)
            try:
                scheme.load_state_dict(coupler)
            except (ValueError, KeyError) as exc:
                raise CheckpointError(f"checkpoint {where}: coupler state does not fit: {exc}") from exc
    finally:
        if f is not None:
            f.close()
    state = comm.bcast(state, root=0)
    if problem.valve is not None:
        if state.get("valve") is None:
            raise CheckpointError(f"checkpoint {where} holds no absorption-valve state")
        try:
            problem.valve.load_state_dict(state["valve"])
        except KeyError as exc:
            raise CheckpointError(f"checkpoint {where}: {exc}") from exc
    problem.time = state["time"]
    return state


def load_initial_state(source: Path, problem) -> dict:
    """Set every subsolver's state from a checkpoint of *any* run on the same
    mesh and dt (e.g. the periodic physiological state as the start of an
    injection run): ``source`` is a run directory. Coupler and valve start
    fresh. Returns the manifest (its ``step``, ``time`` and ``config``).
    CheckpointError if the file is corrupt or a subsolver does not match."""
    manifest = read_manifest(source)
    f = _open(source, manifest, problem.comm)
    try:
        _load_subsolvers(f, problem, f"{source}/{manifest['file']}")
    finally:
        if f is not None:
            f.close()
    return manifest
