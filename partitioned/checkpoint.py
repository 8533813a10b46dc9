"""Run checkpoints: everything the time loop needs to continue a run bit for bit.

A run directory holds ``checkpoint.json`` (the manifest: step, time, the
validated config, process count, file name, size and SHA-256) and
``checkpoints/step_<k>.h5`` (the state after ``k`` completed steps):

* ``subsolvers/<name>``: each subsolver's :meth:`~subsolvers.base.Subsolver.save_checkpoint`
  (matched by dof labels and coordinates on load, so a mesh or dt mismatch is
  named by the subsolver);
* ``coupler/rank<r>``: the partitioned scheme's ``state_dict()`` of every
  process, pickled (whatever the scheme and its acceleration return);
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
from pathlib import Path

import numpy as np

MANIFEST = "checkpoint.json"
FORMAT = 1
#: config keys a resumed run may change: they do not alter the steps already done
RESUMABLE_CHANGES = ("time.end_time", "time.cycles", "output.directory", "output.field_interval",
                     "output.checkpoint_interval")


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, corrupt or does not match the run
    (the message names what and where)."""


def storable_config(cfg: dict) -> dict:
    """The validated config without its bookkeeping keys (``_source``, ...)."""
    return {k: copy.deepcopy(v) for k, v in cfg.items() if not k.startswith("_")}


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
    run may not change (NaN equals NaN)."""
    a, b = _flatten(storable_config(stored)), _flatten(storable_config(cfg))
    diffs = []
    for key in sorted(set(a) | set(b)):
        if key.startswith(RESUMABLE_CHANGES):
            continue
        if json.dumps(a.get(key), sort_keys=True) != json.dumps(b.get(key), sort_keys=True):
            diffs.append(f"{key} = {a.get(key, '(absent)')!r} in the checkpoint, "
                         f"{b.get(key, '(absent)')!r} here")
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


def save(outdir: Path, cfg: dict, problem, solver, step: int, time: float, loop_state: dict) -> Path:
    """Write the checkpoint after ``step`` completed steps at ``time`` [s].
    Collective; rank 0 writes, straight into a temporary file: the coupler's
    state (interface Newton's Krylov store: GBs in 3D) is held once on its
    own rank and sent to rank 0 one rank at a time, in chunks, never
    gathered or copied into an in-memory file. An OSError (disk full, ...)
    on rank 0 is kept while the collective part goes on, then raised on
    every rank; the previous checkpoint then stays valid."""
    import h5py
    comm = problem.comm
    outdir = Path(outdir)
    path = outdir / "checkpoints" / f"step_{step:06d}.h5"
    tmp = path.with_name(path.name + ".tmp")
    f, real, err = None, None, None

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
    for name, sub in problem.subsolvers.items():
        g = group(f"subsolvers/{name}") if comm.rank == 0 else None
        try:
            sub.save_checkpoint(g)
        except OSError as exc:  # rank 0's write, after the subsolver's gather
            err, f = err or exc, sink()
    scheme = getattr(solver, "scheme", None)
    blob = pickle.dumps(scheme.state_dict() if scheme is not None else None,
                        protocol=pickle.HIGHEST_PROTOCOL)
    sizes = comm.gather(len(blob), root=0)
    if comm.rank == 0:
        coupler = group("coupler")
        for r, size in enumerate(sizes):
            try:
                ds = coupler.create_dataset(f"rank{r}", (size,), dtype=np.uint8)
            except OSError as exc:
                err, f = err or exc, sink()
                ds = None
            if r == 0:
                try:
                    if ds is not None:
                        ds[:] = np.frombuffer(blob, dtype=np.uint8)
                except OSError as exc:  # the other ranks are sending: keep receiving
                    err = err or exc
                continue
            buf = np.empty(min(_CHUNK, size), dtype=np.uint8)
            for off in range(0, size, _CHUNK):
                n = min(_CHUNK, size - off)
                comm.Recv(buf[:n], source=r, tag=11)
                if ds is not None:
                    try:
                        ds[off:off + n] = buf[:n]
                    except OSError as exc:
                        err, ds = err or exc, None
    else:
        data = np.frombuffer(blob, dtype=np.uint8)
        for off in range(0, len(blob), _CHUNK):
            comm.Send(data[off:off + _CHUNK], dest=0, tag=11)
    del blob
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
                        "config": storable_config(cfg)}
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
    """Restore subsolvers, coupler and valve from the run's checkpoint;
    returns the loop state saved with it (step, time, iterations, ...).
    Collective."""
    comm = problem.comm
    where = f"{outdir}/{manifest['file']}"
    scheme = getattr(solver, "scheme", None)
    if scheme is not None and manifest["processes"] != comm.size:
        raise CheckpointError(f"checkpoint {where} was written on {manifest['processes']} "
                              f"process(es), this run has {comm.size}: the coupler's state is "
                              f"split by process, so resume with mpirun -n {manifest['processes']}")
    f = _open(outdir, manifest, comm)
    state, blobs, err = None, None, None
    try:
        _load_subsolvers(f, problem, where)
        if comm.rank == 0:
            try:
                state = json.loads(f.attrs["state"])
                blobs = [bytes(np.asarray(f[f"coupler/rank{r}"])) for r in range(manifest["processes"])]
            except (KeyError, ValueError, OSError) as exc:
                err = CheckpointError(f"checkpoint {where} is incomplete: {exc}")
    finally:
        if f is not None:
            f.close()
    _bcast_error(comm, err)
    state = comm.bcast(state, root=0)
    if scheme is not None:
        blob = comm.scatter(blobs, root=0)
        coupler = pickle.loads(blob)
        if coupler is None:
            raise CheckpointError(f"checkpoint {where} was written by a monolithic run: it "
                                  "holds no coupler state")
        try:
            scheme.load_state_dict(coupler)
        except (ValueError, KeyError) as exc:
            raise CheckpointError(f"checkpoint {where}: coupler state does not fit: {exc}") from exc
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
