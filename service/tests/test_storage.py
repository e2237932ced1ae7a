"""Storage: atomic install, locked job updates across processes, pagination tokens."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time

import numpy as np
import pytest

from service.pagination import paginate
from service.problems import ProblemError
from service.storage import NotFound, Storage


def test_record_roundtrip_and_delete(tmp_path):
    st = Storage(tmp_path)
    arrays = [np.arange(5.0), np.linspace(0, 1, 5)]
    st.save_record("rec_1", {"id": "rec_1", "channels": [{"name": "u"}, {"name": "/imu/y"}]}, arrays)
    got = st.record_arrays("rec_1")
    assert list(got) == ["u", "/imu/y"]
    np.testing.assert_array_equal(got["/imu/y"], arrays[1])
    with pytest.raises(FileExistsError):
        st.save_record("rec_1", {"id": "rec_1", "channels": []}, [])
    st.delete_record("rec_1")
    with pytest.raises(NotFound):
        st.record_summary("rec_1")
    with pytest.raises(NotFound):
        st.record_summary("../etc")
    assert not list((tmp_path / "tmp").iterdir()) and not list((tmp_path / "trash").iterdir())


def _bump(root: str, n: int) -> None:
    st = Storage(root)
    for _ in range(n):
        st.update_job("job_1", lambda d: {**d, "count": d["count"] + 1})


def test_job_updates_are_serialised_across_processes(tmp_path):
    st = Storage(tmp_path)
    assert st.create_job({"id": "job_1", "count": 0})
    assert not st.create_job({"id": "job_1", "count": 99})  # ids are claimed atomically
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_bump, args=(str(tmp_path), 50)) for _ in range(3)]
    for p in procs:
        p.start()
    _bump(str(tmp_path), 50)
    for p in procs:
        p.join()
    assert st.load_job("job_1")["count"] == 200


def test_pagination_is_stable_and_bound_to_filters():
    items = [{"id": f"x{i}", "created_ts": float(i // 2)} for i in range(7)]
    seen, token = [], None
    while True:
        page, token = paginate(items, 3, token, {"k": 1})
        seen += [x["id"] for x in page]
        if token is None:
            break
    assert sorted(seen) == sorted(x["id"] for x in items) and len(seen) == 7
    _, token = paginate(items, 3, None, {"k": 1})
    with pytest.raises(ProblemError):
        paginate(items, 3, token, {"k": 2})


def test_job_outputs_are_read_from_the_outcome_bundle_or_an_older_out_tree(tmp_path):
    from service.storage import JobOutputs

    st = Storage(tmp_path)
    for job_id in ("job_new", "job_old"):
        st.create_job({"id": job_id, "status": "running", "attempt": 1})
    outputs = JobOutputs(b'{"a": 1}', {"loss": b"npz-bytes"}, {"model.npz": b"12345"})
    st.update_job("job_new", lambda d: {**d, "status": "succeeded"}, outputs=outputs)
    old = st.job_dir("job_old") / "out"  # the layout before outcome.zip
    (old / "curves").mkdir(parents=True)
    (old / "artifacts").mkdir()
    (old / "result.json").write_bytes(b'{"a": 1}')
    (old / "curves" / "loss.npz").write_bytes(b"npz-bytes")
    (old / "artifacts" / "model.npz").write_bytes(b"12345")
    for job_id in ("job_new", "job_old"):
        assert st.result_bytes(job_id) == b'{"a": 1}'
        assert st.curve_names(job_id) == ["loss"] and st.curve_file(job_id, "loss").read() == b"npz-bytes"
        assert st.artifact_names(job_id) == ["model.npz"] and st.artifact_size(job_id, "model.npz") == 5
        assert st.artifact_bytes(job_id, "model.npz") == b"12345"
        with pytest.raises(NotFound):
            st.curve_file(job_id, "nope")
        with pytest.raises(NotFound):
            st.artifact_bytes(job_id, "../x")
    assert st.load_job("job_new")["status"] == "succeeded"
    with pytest.raises(NotFound):
        st.result_bytes("job_missing")


def test_the_outcome_bundle_is_a_zip_that_zipfile_reads_member_for_member(tmp_path):
    """``stored_zip``'s bytes against ``zipfile``'s own reading (names, data, CRC-32 checked by
    ``testzip``), a non-ASCII name and an empty member included."""
    import zipfile

    from service.storage import stored_zip

    rng = np.random.default_rng(5)
    members = [("job.json", b'{"id":"j"}'), ("result.json", rng.bytes(70_000)),
               ("curves/\u00e9t\u00e9.npz", b""), ("artifacts/model.npz", rng.bytes(300_001))]
    path = tmp_path / "b.zip"
    path.write_bytes(b"".join(stored_zip(members, when=1.7e9)))
    with zipfile.ZipFile(path) as z:
        assert z.testzip() is None
        assert [(i.filename, z.read(i)) for i in z.infolist()] == members
        assert all(i.compress_type == zipfile.ZIP_STORED for i in z.infolist())
        assert z.getinfo("result.json").date_time[0] == time.localtime(1.7e9).tm_year


def test_a_job_document_comes_from_the_bundle_while_job_json_is_not_terminal(tmp_path):
    """Whatever non-terminal state job.json was left in (or none readable), the bundle's document answers;
    a bundle written by ``zipfile`` with the document not first (the layout of older data) is read too."""
    import zipfile

    from service.storage import OUTCOME, JobOutputs

    st = Storage(tmp_path)
    st.create_job({"id": "job_1", "status": "queued", "attempt": 1})
    st.update_job("job_1", lambda d: {**d, "status": "running"}, fsync=False)
    ended = st.update_job("job_1", lambda d: {**d, "status": "succeeded"}, outputs=JobOutputs(b"{}"))
    path = st.job_dir("job_1") / "job.json"
    for left in (b'{"id":"job_1","status":"running","attempt":1}', b'{"id":"job_1","status":"queued"}',
                 b"", b'{"id": "job_1", "st'):
        path.write_bytes(left)
        assert st.load_job("job_1") == ended
    with zipfile.ZipFile(st.job_dir("job_1") / OUTCOME, "w") as z:  # deflated, the document last
        z.writestr("result.json", b"{}", compress_type=zipfile.ZIP_DEFLATED)
        z.writestr("job.json", json.dumps({**ended, "older": True}), compress_type=zipfile.ZIP_DEFLATED)
    assert st.load_job("job_1") == {**ended, "older": True}
    path.write_bytes(json.dumps({**ended, "status": "canceled"}).encode())  # terminal: job.json is the truth
    assert st.load_job("job_1")["status"] == "canceled"
    (st.job_dir("job_1") / OUTCOME).unlink()
    path.write_bytes(b"")
    with pytest.raises(NotFound):
        st.load_job("job_1")


def test_a_job_document_write_steps_over_a_temporary_file_a_crash_left(tmp_path, monkeypatch):
    import itertools
    import os

    import service.storage as storage

    st = Storage(tmp_path)
    st.create_job({"id": "job_1", "status": "queued", "attempt": 1})
    monkeypatch.setattr(storage, "_tmp_counter", itertools.count(7))
    left = st.job_dir("job_1") / f".job.json.{os.getpid()}-{storage._TMP_TOKEN}-7.tmp"
    left.write_bytes(b"half a docu")
    st.update_job("job_1", lambda d: {**d, "status": "running"})
    assert st.load_job("job_1")["status"] == "running" and left.read_bytes() == b"half a docu"


def test_an_outcome_is_indexed_while_its_fsync_runs(tmp_path, monkeypatch):
    """The bundle's one fsync, ``installed`` and the listing-index write overlap; ``stored`` runs once
    all are done."""
    import threading

    from service.storage import JobOutputs

    st = Storage(tmp_path)
    st.create_job({"id": "job_1", "status": "running", "attempt": 1})
    entered, indexed, installed, fsynced = (threading.Event() for _ in range(4))
    index_put = st.index.put_job

    def put_job(doc, *args):
        index_put(doc, *args)
        indexed.set()

    real_fsync = os.fsync

    def fsync(fd: int) -> None:
        entered.set()
        assert installed.wait(10), "installed waited for the fsync"
        assert indexed.wait(10), "the index write waited for the fsync"
        real_fsync(fd)
        fsynced.set()

    def on_installed(doc):
        assert st.load_job("job_1")["status"] == "succeeded"  # readers find the bundle
        assert entered.wait(10), "the fsync waited for installed"
        installed.set()

    monkeypatch.setattr(st.index, "put_job", put_job)
    monkeypatch.setattr(os, "fsync", fsync)
    seen = []
    st.update_job("job_1", lambda d: {**d, "status": "succeeded"}, outputs=JobOutputs(b"{}"),
                  installed=on_installed, stored=lambda d: seen.append(fsynced.is_set()))
    assert seen == [True] and st.load_job("job_1")["status"] == "succeeded"


def test_a_job_created_not_yet_durable_is_listed_by_make_job_durable_without_undoing_a_later_state(
    tmp_path,
):
    """A submission lists its job after queueing it: a worker may have run the job (and listed its
    state) before the creation's row is written, which must then not bring the job back to queued."""
    st = Storage(tmp_path)
    listed = lambda: [(d["id"], d["status"]) for d in st.page_jobs({}, None, 10)[0]]  # noqa: E731
    first = {"id": "job_1", "status": "queued", "attempt": 1}
    assert st.create_job(first, durable=False)
    assert st.load_job("job_1") == first and listed() == []
    st.make_job_durable(first)
    assert listed() == [("job_1", "queued")]
    second = {"id": "job_2", "status": "queued", "attempt": 1}
    st.create_job(second, durable=False)
    st.update_job("job_2", lambda d: {**d, "status": "running"}, fsync=False)
    st.make_job_durable(second)
    assert dict(listed()) == {"job_1": "queued", "job_2": "running"}


def test_two_storage_objects_of_one_process_exclude_each_other(tmp_path):
    """POSIX record locks do not exclude the threads of one process: the job lock's thread lock is the
    process's, so updates through two ``Storage`` objects on one directory are not lost."""
    import threading

    a, b = Storage(tmp_path), Storage(tmp_path)
    a.create_job({"id": "job_1", "status": "queued", "attempt": 1, "count": 0})

    def bump(st: Storage) -> None:
        for _ in range(200):
            st.update_job("job_1", lambda d: {**d, "count": d["count"] + 1}, fsync=False)

    threads = [threading.Thread(target=bump, args=(s,)) for s in (a, b)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert a.load_job("job_1")["count"] == 400


@pytest.mark.parametrize("by_zipfile", [False, True])
def test_a_record_npz_reads_back_with_np_load_bit_for_bit(tmp_path, monkeypatch, by_zipfile):
    """``write_npz`` from the arrays' memory (``stored_zip``), and by ``zipfile`` where the plain zip
    format would overflow, gives what ``np.load`` reads: float64 members in order, strided and integer
    input included."""
    import zipfile

    from service import storage

    if by_zipfile:
        monkeypatch.setattr(storage, "stored_zip", lambda members, when=None: None)
    rng = np.random.default_rng(3)
    arrays = {"c0": rng.standard_normal(70_001), "c1": np.arange(9)[::2], "c2": np.empty(0)}
    fd = os.open(tmp_path / "data.npz", os.O_WRONLY | os.O_CREAT | os.O_EXCL)
    try:
        storage.write_npz(fd, arrays)
    finally:
        os.close(fd)
    with zipfile.ZipFile(tmp_path / "data.npz") as z:
        assert z.testzip() is None
    with np.load(tmp_path / "data.npz", allow_pickle=False) as z:
        assert list(z.keys()) == list(arrays)
        for key, a in arrays.items():
            assert z[key].dtype == np.float64
            np.testing.assert_array_equal(z[key], a)


def _table(n: int, n_columns: int = 4) -> np.ndarray:
    return np.random.default_rng(n).standard_normal((n_columns, n))


def test_a_column_file_written_as_rows_arrive_is_the_npz_of_the_records_columns(tmp_path, monkeypatch):
    """Rows appended in uneven pieces (background fdatasyncs on the way), the members named in another
    order than the table's, read back by ``np.load`` and ``zipfile``'s CRC check, installed as a record."""
    import zipfile

    from service.storage import ColumnFile

    monkeypatch.setattr(ColumnFile, "SYNC_BYTES", 4096)
    st = Storage(tmp_path)
    table = _table(5000)
    columns = st.new_column_file(4, 5200)
    assert columns is not None
    for a, b in [(0, 1), (1, 1700), (1700, 1700), (1700, 5000)]:
        columns.append([np.ascontiguousarray(c[a:b]) for c in table])
    order = [1, 2, 3, 0]  # the channels, then the time column (the table's first)
    arrays = [table[j] for j in order]
    data = st.column_record_data(columns, order, arrays)
    assert data is not None and st.column_record_data(columns, order[:3], arrays[:3]) is None
    st.save_record("rec_1", {"id": "rec_1", "channels": [{"name": k} for k in "uyw"]}, arrays, data)
    path = st.record_dir("rec_1") / "data.npz"
    with zipfile.ZipFile(path) as z:
        assert z.testzip() is None and z.namelist() == ["c0.npy", "c1.npy", "c2.npy", "c3.npy"]
    with np.load(path, allow_pickle=False) as z:
        for i, j in enumerate(order):
            np.testing.assert_array_equal(z[f"c{i}"], table[j])
    assert list(st.record_arrays("rec_1")) == ["u", "y", "w"]
    columns.discard()  # after the install: nothing to remove
    assert path.exists() and not list((tmp_path / "tmp").iterdir())


def test_a_column_file_that_cannot_hold_the_record_is_not_used_and_is_removed(tmp_path):
    from service.storage import ColumnFile

    st = Storage(tmp_path)
    table = _table(300, 2)
    over = st.new_column_file(2, 200)
    over.append([table[0][:150].copy(), table[1][:150].copy()])
    over.append([table[0][150:].copy(), table[1][150:].copy()])  # past the capacity
    short = st.new_column_file(2, 400)
    short.append([table[0][:100].copy(), table[1][:100].copy()])
    ints = st.new_column_file(2, 400)
    ints.append([np.arange(300), np.arange(300)])
    cases = [(over, [0, 1], 300), (short, [0, 1], 300), (ints, [0, 1], 300), (short, [1], 100)]
    for columns, order, n_rows in cases:  # past its capacity, fewer rows, not float64, a column left out
        assert isinstance(columns, ColumnFile) and not columns.fits(order, n_rows)
    assert short.fits([1, 0], 100)
    for columns in (over, short, ints):
        columns.discard()
    assert not list((tmp_path / "tmp").iterdir())
    assert st.new_column_file(4, 1 << 30) is None  # beyond the plain zip format's 4 GiB


def test_record_data_begun_early_is_used_only_for_the_same_arrays(tmp_path):
    st = Storage(tmp_path)
    arrays = [np.arange(5.0), np.linspace(0, 1, 5)]
    early = st.write_record_data(arrays)
    changed = [arrays[0], arrays[1] * 2]  # the checks gave other arrays: the early write is dropped
    st.save_record("rec_1", {"id": "rec_1", "channels": [{"name": "u"}, {"name": "y"}]}, changed, early)
    np.testing.assert_array_equal(st.record_arrays("rec_1")["y"], changed[1])
    same = st.write_record_data(arrays)
    st.save_record("rec_2", {"id": "rec_2", "channels": [{"name": "u"}, {"name": "y"}]}, arrays, same)
    np.testing.assert_array_equal(st.record_arrays("rec_2")["y"], arrays[1])
    assert not list((tmp_path / "tmp").iterdir())  # the discarded early write is gone


def test_a_column_file_whose_row_estimate_was_far_too_high_is_not_used(tmp_path):
    """Its gaps would count in the record's size (a table whose first lines are much longer than the
    rest): the record is written as usual instead."""
    st = Storage(tmp_path)
    table = _table(50_000, 2)
    columns = st.new_column_file(2, 200_000)
    columns.append([table[0].copy(), table[1].copy()])
    assert not columns.fits([0, 1], 50_000)
    near = st.new_column_file(2, 51_000)
    near.append([table[0].copy(), table[1].copy()])
    assert near.fits([0, 1], 50_000)
    columns.discard()
    near.discard()
