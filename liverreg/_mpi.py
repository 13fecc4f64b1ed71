"""Rank 0's work, with its answer or its error on every rank."""

from __future__ import annotations

import pickle

from mpi4py import MPI


def on_root(comm: MPI.Comm, fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` on rank 0 alone; its answer, or its error, on every rank.

    Collective. The file system work of a run is rank 0's; had it failed there (a full
    disk, a folder gone, an interrupt), the other ranks would wait at the next
    collective call for ever. Here they raise the same error (a RuntimeError naming
    it where it cannot be pickled), and rank 0 raises its own, traceback included.
    ``fn`` must not itself be collective, and its answer should be small (it is
    broadcast).
    """
    value = error = None
    if comm.rank == 0:
        try:
            value = fn(*args, **kwargs)
        except BaseException as e:  # noqa: BLE001 - handed to every rank, raised there
            error = e
    if comm.size > 1:
        data = None
        if comm.rank == 0:
            try:
                data = pickle.dumps(("value", value) if error is None
                                    else ("error", _picklable(error)))
            except Exception as e:  # noqa: BLE001 - an answer that cannot be sent
                error = RuntimeError(f"rank 0's answer cannot be sent to the other ranks "
                                     f"({type(e).__name__}: {e})")
                data = pickle.dumps(("error", error))
        kind, got = pickle.loads(comm.bcast(data, root=0))
        if comm.rank != 0:
            value, error = (got, None) if kind == "value" else (None, got)
    if error is not None:
        raise error
    return value


def _picklable(e: BaseException) -> BaseException:
    """``e`` if it survives pickling, else a RuntimeError naming it."""
    try:
        pickle.loads(pickle.dumps(e))
        return e
    except Exception:  # noqa: BLE001 - any failure to round-trip
        return RuntimeError(f"{type(e).__name__} on rank 0: {e}")
