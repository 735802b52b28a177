"""Run files: one crash-safe HDF5 file per run, readable by plain h5py and by labctl.

This ``__init__`` is the store's public API; the parts behind it are private modules:
``_writer`` (:class:`RunWriter`), ``_reader`` (:func:`open_run`), ``_journal`` (the
plain-text journal), ``_layout`` (names, codes, errors, drum geometry shared by writer and
reader), ``_recovery`` (:func:`mark_failed`), ``_provenance``, ``_h5tune`` (HDF5 creation
properties h5py does not wrap), ``_disk`` (size estimate, free space, reserve, fsync) and
``_signals`` (stop signals held during a commit). Callers import from ``labctl.store`` only.

A run is written to ``DIR/<run-id>.h5``; its side folder ``DIR/<run-id>/`` holds the
journal ``journal.jsonl`` (a second, plain-text record of every θ row, see
:mod:`labctl.store._journal`) and, while the run is open, a disk-space reserve.
Why the file is made this way is recorded in ``docs/decisions/0001-run-file-crash-safety.md``.

Writing (used by the engine)::

    with RunWriter(run_id, out_dir, protocol_text, provenance, n_drums) as run:
        run.begin_avalanche(theta_start_deg, start_time_utc, drum_geometry, roll)
        run.log_stage(time_s, position_deg)            # durable with the next commit
        ack = run.record(time_s, raw, theta_deg, sigma_deg, quality,
                         theta_true_deg=None, stage_deg=None, seq=None)
        run.event(time_s, step, message)               # durable on return
        run.end_avalanche()
        run.close("completed", "")                     # or "aborted" / "failed"

Reading (``labctl show``, analysis)::

    with open_run(path) as run:                         # RunFileError if unreadable
        run.status, run.reason, run.protocol_text, run.stage_identity, run.camera_identity
        av = run.avalanches[0]                          # Avalanche: committed rows only
        av.time_s, av.theta_deg, av.sigma_deg, av.quality, av.theta_true_deg, av.frame(0)
        run.summary_dict()                              # JSON-ready, for ``--json``
        run.verify()                                    # frame CRCs, journal agreement

Crash recovery: a run whose writer died reads as status ``"running"`` with every committed
row; ``mark_failed(path, reason, keep_original=True)`` (explicit, never automatic) rebuilds
it into a fresh file closed as ``"failed"`` with a reason, and keeps the crashed original in
the side folder. Disk space: :func:`estimate_run_bytes`, :func:`check_disk_space`; a full
disk during a run raises :class:`DiskSpaceError` after the file is closed consistently.
Provenance: :func:`collect_provenance`. Quality codes (:class:`labctl.quality.Quality`, ``.code``):
0 ok, 1 suspension, 2 out_of_frame, 3 poor_fit, 4 missing.

Crash safety. ``record`` returns only after the frame and its θ are on disk: the journal line
is appended and fsynced, the HDF5 data is flushed and fsynced, then the committed-row
counters are advanced, flushed and fsynced. Readers read only committed rows, so a row torn
by a kill is never seen. The file uses HDF5's earliest format (no superblock status flags),
so after a SIGKILL it opens with plain ``h5py.File(path, "r")``, without ``h5clear``.
While the writer runs, HDF5's file lock keeps other processes out; read the journal for
live progress. Ctrl-C and SIGTERM during a write are held back until it is committed.

Layout (``n`` frames, ``m`` stage samples, ``D`` drums; every time in seconds, every angle
in degrees, pixels of the raw frame)::

    /                     NXroot  @default="avalanche_01" @status @reason @labctl_version
                          @run_id @n_drums @n_avalanches @start_time @end_time @file_name
                          @file_time @creator @creator_version @HDF5_Version @h5py_version
                          @labctl_run_format @simulated @recovery @hdf5_structure
    /protocol             string: the protocol text as run (@sha256)
    /provenance           NXcollection: json (the whole provenance dict), versions/, stage/,
                          camera/ (attributes), lab_file_text, host, seed, command_line ...
    /events               NXcollection @n_committed: time_s (run clock), utc, avalanche
                          (0 = between avalanches), step, message
    /avalanche_NN         NXentry @default="theta" @theta_start_deg @start_time @end_time
                          @n_committed; title, start_time (NeXus fields)
      theta/              NXdata @signal="drum_01" @auxiliary_signals=[drum_02 ...]
                          @axes=["time_s"]: time_s (n,) since the tilt ended,
                          theta_deg (n,D) NaN where unmeasurable, sigma_deg (n,D),
                          quality (n,D) enum uint8 (see Quality), drum_KK (n,) and
                          drum_KK_errors (n,) per drum for viewers
      theta_map/          NXdata @signal="theta_deg" @axes=["time_s","drum"] (hard links)
      frames/             NXcollection: data (n,) vlen uint8 = the camera's bytes,
                          time_s (hard link), seq, size_bytes, crc32, stage_deg (n,)
      stage/              NXcollection @n_committed: time_s (m,), position_deg (m,),
                          drum_centre_x_px, drum_centre_y_px, drum_radius_px,
                          roll_offset_deg (D,)
      simulation/         theta_true_deg (n,D) — simulated runs (seed in the provenance)
      preview/            NXdata: data (n,64,96) uint8 grey thumbnails (@CLASS="IMAGE")
      instrument/         NXinstrument: stage (NXpositioner), camera (NXdetector), each
                          with fabrication (NXfabrication) and identity (NXcollection)
      sample/             NXsample: the protocol's batch and drum numbers

``time_s`` (frames) and ``drum`` are HDF5 dimension scales, attached to every per-frame and
per-drum dataset when the avalanche is created (netCDF readers see named dimensions); the
stage log's ``time_s`` is the scale of its own samples. ``theta/`` and ``theta_map/`` carry
``@SILX_style`` (log time axis for silx and h5web).

Datasets grow by one row per record; a file that crashed may hold one uncommitted row beyond
``@n_committed`` (NaN-filled or partly written); :func:`mark_failed` rebuilds the run without
it. All structure (groups, datasets, attributes) of an avalanche is created, and committed,
in ``begin_avalanche``; recording only appends rows and updates values in place, and the
group and chunk indexes are sized at creation (:mod:`labctl.store._h5tune`) so they do not
split, so a kill in the middle of a flush cannot detach anything already committed.
The writer is not thread-safe: one thread (the engine's) owns a ``RunWriter``.
"""

from labctl.quality import Quality
from labctl.store._disk import DEFAULT_RESERVE_BYTES, check_disk_space, estimate_run_bytes
from labctl.store._journal import Journal, JournalWriter, decode_line, encode_line, read_journal
from labctl.store._layout import (
    JOURNAL_NAME,
    DiskSpaceError,
    DrumGeometry,
    RunFileError,
    RunStatus,
    check_run_id,
    run_dir_path,
)
from labctl.store._nexus import frame_thumbnail
from labctl.store._provenance import collect_provenance, software_versions
from labctl.store._reader import Avalanche, Event, IntegrityReport, RunFile, open_run
from labctl.store._recovery import Interruption, mark_failed, mark_interrupted
from labctl.store._writer import RunWriter, WriterStats

__all__ = [
    "DEFAULT_RESERVE_BYTES",
    "JOURNAL_NAME",
    "Avalanche",
    "DiskSpaceError",
    "DrumGeometry",
    "Event",
    "IntegrityReport",
    "Interruption",
    "Journal",
    "JournalWriter",
    "Quality",
    "RunFile",
    "RunFileError",
    "RunStatus",
    "RunWriter",
    "WriterStats",
    "check_disk_space",
    "check_run_id",
    "collect_provenance",
    "decode_line",
    "encode_line",
    "estimate_run_bytes",
    "frame_thumbnail",
    "mark_failed",
    "mark_interrupted",
    "open_run",
    "read_journal",
    "run_dir_path",
    "software_versions",
]
