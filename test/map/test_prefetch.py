"""MapStore background prefetch: cells loaded ahead of need by the store's thread, under the byte budget, without
evicting the cells in view or in the request; a failed background load reported (log, load_log, failed_cells)
and the view served from the cells that load; a load in flight never visible half-done nor read twice; close()
joins the thread. On test_store's 2 x 2 map of 10 m cells (40 Gaussians each)."""

from __future__ import annotations

import logging
import os
import sys
import threading
import time

import numpy as np
import pytest

from hi2gsloc_ros.map.store import PREFETCH_NICE, MapError, MapStore

from .test_store import CAM, build_map, cell_bytes, nadir

WAIT_S = 30.0  # generous: the shared CI machine may be busy; the loads themselves take milliseconds


@pytest.fixture
def map_dir(tmp_path):
    path, clouds, _ = build_map(tmp_path / "map")
    return path, clouds


def _prefetch_threads() -> set[threading.Thread]:
    """Running prefetch threads. Tests compare against the set from before their store existed: a store another
    test left open (its daemon thread idles until the store is closed) is not this test's."""
    return {t for t in threading.enumerate() if t.name == "map-prefetch"}


def test_prefetch_loads_the_requested_cells_before_they_are_needed(map_dir):
    path, clouds = map_dir
    before = _prefetch_threads()
    with MapStore(path) as store:
        store.prefetch([2, 3])
        assert store.wait_prefetch(WAIT_S)
        assert store.loaded_cell_ids == [2, 3]
        loads = [(ld.cell_id, ld.source, ld.error) for ld in store.load_log]
        assert loads == [(2, "prefetch", ""), (3, "prefetch", "")]
        # the render path then finds them resident: no read of its own
        g = store.gaussians_for_view(CAM, nadir(15, 10, 4), crop=False)  # cells 2 and 3
        np.testing.assert_array_equal(g.means, np.concatenate([clouds[2].means, clouds[3].means]))
        assert len(store.load_log) == 2
        with pytest.raises(MapError, match=r"no cell 9"):
            store.prefetch([9])
    assert not _prefetch_threads() - before


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice values are a Linux feature")
def test_the_prefetch_thread_reads_at_a_low_priority_and_only_it(map_dir):
    """The prefetch thread runs at PREFETCH_NICE (it reads on the CPU time the tracker leaves); the process's
    other threads keep their priority."""
    path, _ = map_dir
    mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    with MapStore(path) as store:
        store.prefetch([1])
        assert store.wait_prefetch(WAIT_S)
        worker = store._worker
        assert worker is not None and worker.native_id is not None
        assert os.getpriority(os.PRIO_PROCESS, worker.native_id) == max(PREFETCH_NICE, mine)
        assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == mine


def test_prefetch_stays_within_the_budget_and_keeps_the_needed_cells(map_dir):
    path, _ = map_dir
    one = cell_bytes(path)
    with MapStore(path, budget_bytes=2 * one) as store:
        store.gaussians_for_view(CAM, nadir(5, 5, 4))  # the view needs cell 0 (a demand load)
        assert store.loaded_cell_ids == [0]
        store.prefetch([1, 2, 3])
        assert store.wait_prefetch(WAIT_S)
        # cell 1 fits; 2 and 3 would need the eviction of a cell in view or in the request: skipped
        assert store.loaded_cell_ids == [0, 1] and store.prefetch_skipped == 2
        store.prefetch([3])  # the request moved on: cell 1 is no longer protected, the LRU cell outside it goes
        assert store.wait_prefetch(WAIT_S)
        assert store.loaded_cell_ids == [0, 3]
        assert store.peak_resident_bytes <= store.budget_bytes

        # prefetch requests and demand loads from other threads at once: never over the budget
        errors, over = [], []

        def demand(seed):
            rng = np.random.default_rng(seed)
            try:
                for cid in rng.integers(0, 4, 30):
                    assert len(store.load_cell(int(cid))) == 40
                    if store.resident_bytes > store.budget_bytes:
                        over.append(store.resident_bytes)
            except Exception as e:  # collected: exceptions in threads would otherwise be lost
                errors.append(e)

        threads = [threading.Thread(target=demand, args=(s,)) for s in range(3)]
        for t in threads:
            t.start()
        rng = np.random.default_rng(9)
        for _ in range(30):
            store.prefetch(rng.permutation(4)[:2].tolist())
            time.sleep(0.002)
        for t in threads:
            t.join()
        assert store.wait_prefetch(WAIT_S)
        assert errors == [] and over == []
        assert store.peak_resident_bytes <= store.budget_bytes
        assert {ld.source for ld in store.load_log} == {"demand", "prefetch"}


def test_a_failed_background_load_is_reported_and_the_view_is_served_from_the_other_cells(map_dir, caplog):
    path, clouds = map_dir
    feats = path / "cells" / "cell_001_features.npy"
    data = bytearray(feats.read_bytes())
    data[-1] ^= 0xFF  # same size, different content: the SHA-256 check at the first load fails
    feats.write_bytes(bytes(data))
    with MapStore(path) as store, caplog.at_level(logging.ERROR, logger="hi2gsloc_ros.map.store"):
        store.prefetch([1, 0])
        assert store.wait_prefetch(WAIT_S)
        assert store.loaded_cell_ids == [0]  # cell 1 never entered the cache, not even partly
        assert "cell_001_features.npy: SHA-256 mismatch" in store.failed_cells[1]
        failed = [ld for ld in store.load_log if ld.error]
        assert [(ld.cell_id, ld.source, ld.nbytes) for ld in failed] == [(1, "prefetch", 0)]
        assert any("cell 1 could not be loaded (prefetch load)" in r.getMessage() for r in caplog.records)
        assert store.summary()["failed_cells"] == {"1": store.failed_cells[1]}
        # a view over cells 0 and 1: served from cell 0, the broken cell left out (not re-hashed every frame)
        g = store.gaussians_for_view(CAM, nadir(5, 10, 4), crop=False)
        np.testing.assert_array_equal(g.means, clouds[0].means)
        assert len(store.load_log) == 2
        with pytest.raises(MapError, match=r"every cell in view failed to load"):
            store.gaussians_for_view(CAM, nadir(5, 15, 4))  # only cell 1 in view
        with pytest.raises(MapError, match=r"SHA-256 mismatch"):
            store.load_cell(1)  # an explicit load tries again and raises


class SlowStore(MapStore):
    """The real store with each cell read held for a moment, so a read is surely in flight while the test looks."""

    read_delay_s = 0.3

    def _read_cell(self, entry):
        time.sleep(self.read_delay_s)
        return super()._read_cell(entry)


def test_a_load_in_flight_is_neither_visible_nor_read_twice(map_dir):
    path, _ = map_dir
    one = cell_bytes(path)
    with SlowStore(path, budget_bytes=3 * one) as store:
        store.prefetch([2])
        deadline = time.monotonic() + WAIT_S
        while 2 not in store._reserved and time.monotonic() < deadline:
            time.sleep(0.001)
        assert 2 in store._reserved
        assert store.loaded_cell_ids == [] and store.resident_bytes == one  # reserved, not cached
        cloud = store.load_cell(2)  # the render path waits for the background read instead of reading again
        assert [(ld.cell_id, ld.source) for ld in store.load_log] == [(2, "prefetch")]
        assert store.load_cell(2) is cloud and store.loaded_cell_ids == [2]


def test_close_joins_the_thread(map_dir):
    path, _ = map_dir
    before = _prefetch_threads()
    store = MapStore(path)
    store.prefetch([0, 1, 2, 3])
    assert len(_prefetch_threads() - before) == 1
    store.close()
    assert not _prefetch_threads() - before
    with pytest.raises(MapError, match=r"prefetch on a closed MapStore"):
        store.prefetch([0])
    assert len(store.load_cell(3)) == 40  # still readable
    store.close()  # twice is fine
