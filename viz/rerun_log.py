"""Rerun logging of SLAM runs: the one module that makes ``rr.*`` calls.

It receives finished values — per-step scans and lines already in the world frame, estimates,
covariances, metrics — and turns them into entities; it computes no estimate (the only
geometry here is drawing: covariance ellipses and uncertainty bands as polylines). Everything
is sent as columns (``send_columns``): a whole run at once after it is over (``demo``,
``compare``), or a step and a map snapshot at a time while mapping (:mod:`viz.live`); the
same methods serve both. Entity hierarchy under a per-run prefix (``naive/``, ``inflated/``)::

    world/truth/walls            static wall segments (simulation)
    world/scan                   points of the current scan
    world/lines                  extracted segments, coloured matched / new / unused
    world/map/lines              landmark segments (their extents)
    world/map/uncertainty        ±2σ band of every landmark (d ± 2σ_d, flaring with σ_α)
    world/robot/pose             heading arrow
    world/robot/uncertainty      2σ position ellipse
    world/trajectory/{estimate,truth,odometry}
    world/loop_closures          segments between the two poses each loop closure joins
    line_space/landmarks, line_space/observations   (α [deg], d [m]) with 2σ ellipses
    metrics/nees_pose, metrics/nees_band/{low,high}, metrics/nis_per_dof,
    metrics/nis_band/{low,high}, metrics/position_error_m
    bias/{k,w}/{estimate,minus_2sigma,plus_2sigma,truth}   the scanner parameters estimated
                                 as states (bias-state policy), over time
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from features.errors import one_line
from features.geometry import line_segments

MATCHED, NEW, UNUSED = 0, 1, 2


LINE_COLOURS = np.array([[40, 200, 60], [250, 170, 20], [150, 150, 150]], dtype=np.uint8)
#: the port of the viewer ``--spawn`` starts (rerun's default)
SPAWN_PORT = 9876
RUN_COLOURS = {
    "naive": [230, 60, 60],
    "inflated": [60, 120, 230],
    "inflated-sources": [140, 60, 200],
    "bias-state": [40, 160, 80],
    "correlated": [230, 150, 30],
    "correlated-consider": [170, 110, 40],
}


_UNIT_CIRCLE = np.vstack(
    (np.cos(np.linspace(0, 2 * np.pi, 33)), np.sin(np.linspace(0, 2 * np.pi, 33)))
)


def ellipse_polylines(centers, covs, n_sigma: float = 2.0) -> np.ndarray:
    """(K, 33, 2) polylines of the n_sigma ellipses of K 2x2 covariances around K centres."""
    centers = np.asarray(centers, dtype=float).reshape(-1, 2)
    covs = np.asarray(covs, dtype=float).reshape(-1, 2, 2)
    if centers.shape[0] == 0:
        return np.zeros((0, _UNIT_CIRCLE.shape[1], 2))
    vals, vecs = np.linalg.eigh(0.5 * (covs + np.swapaxes(covs, 1, 2)))
    scaled = vecs * (n_sigma * np.sqrt(np.maximum(vals, 0.0)))[:, None, :]
    return centers[:, None, :] + np.swapaxes(scaled @ _UNIT_CIRCLE, 1, 2)


def band_polylines(lines, covs, extents, n_sigma: float = 2.0, n: int = 12) -> np.ndarray:
    """(2K, n, 2): the two ±n_sigma lines of K landmarks (alpha, d) over their extents.

    A point at parameter t along the line moves by ``dd - t dalpha`` along the normal, so the
    band half-width is ``n_sigma sqrt(var_d + t^2 var_alpha - 2 t cov_alpha_d)``: d ± 2σ_d at the
    foot of the normal, flaring towards the ends with the angular uncertainty.
    """
    lines = np.asarray(lines, dtype=float).reshape(-1, 2)
    covs = np.asarray(covs, dtype=float).reshape(-1, 2, 2)
    extents = np.asarray(extents, dtype=float).reshape(-1, 2)
    normal = np.column_stack((np.cos(lines[:, 0]), np.sin(lines[:, 0])))  # (K, 2)
    along = np.column_stack((-normal[:, 1], normal[:, 0]))
    t = extents[:, :1] + (extents[:, 1:] - extents[:, :1]) * np.linspace(0, 1, n)[None, :]
    var = covs[:, None, 1, 1] + t * t * covs[:, None, 0, 0] - 2 * t * covs[:, None, 0, 1]
    half = n_sigma * np.sqrt(np.maximum(var, 0.0))  # (K, n)
    base = lines[:, 1, None, None] * normal[:, None, :] + t[..., None] * along[:, None, :]
    upper = base + half[..., None] * normal[:, None, :]
    lower = base - half[..., None] * normal[:, None, :]
    return np.stack((upper, lower), axis=1).reshape(-1, n, 2)


class Recording:
    """A rerun recording sent to any of its sinks at once: an ``.rrd`` file written as it goes
    (``rrd_path``), a viewer spawned for it (``spawn``), a running viewer (``connect``, its
    gRPC URL) or a gRPC server viewers connect to (``serve``, its port; :attr:`url` says
    where). With ``memory`` (alone) the recording is kept in :attr:`memory`, a
    ``rerun.MemoryRecording``."""

    def __init__(
        self,
        app_id: str = "lineslam",
        rrd_path: str | Path | None = None,
        spawn: bool = False,
        blueprint=None,
        connect: str | None = None,
        serve: int | None = None,
        memory: bool = False,
    ):
        import rerun as rr

        from features import LineslamError

        self.rr = rr
        self.stream = rr.RecordingStream(app_id)
        self.url = None
        self.memory = self.stream.memory_recording() if memory else None
        sinks = []
        target = "the recording"
        try:
            if rrd_path is not None:
                target = str(rrd_path)
                sinks.append(rr.FileSink(str(rrd_path)))
            if spawn:
                target = "a spawned rerun viewer"
                rr.spawn(
                    port=SPAWN_PORT, connect=False, hide_welcome_screen=True, recording=self.stream
                )
                sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{SPAWN_PORT}/proxy"))
            if connect is not None:
                target = f"the viewer at {connect}"
                sinks.append(rr.GrpcSink(connect))
            if serve is not None:
                target = f"a gRPC server on port {serve}"
                sinks.append(rr.GrpcServerSink(port=serve))
                self.url = f"rerun+http://127.0.0.1:{serve}/proxy"
            if sinks:
                target = "the recording's sinks"
                self.stream.set_sinks(*sinks, default_blueprint=blueprint)
        except (RuntimeError, OSError, ValueError) as exc:
            raise LineslamError(f"cannot open {target}: {one_line(exc)}") from None

    def warm_up(self) -> None:
        """Load rerun's converters now (they load on first use, in about a second), so that
        the first scan of a live session is not delayed by it. Nothing is sent."""
        rr = self.rr
        xy = np.zeros((1, 2))
        rr.Points2D.columns(positions=xy, radii=[0.1], colors=[[0, 0, 0]])
        rr.LineStrips2D.columns(strips=[xy], radii=[0.1], colors=[[0, 0, 0]])
        rr.Arrows2D.columns(vectors=xy, origins=xy)
        rr.Scalars.columns(scalars=[0.0])
        rr.TimeColumn("step", sequence=np.zeros(1, dtype=np.int64))

    def close(self, timeout_s: float = 10.0) -> str | None:
        """Flush (waiting at most ``timeout_s``) and close, which writes the .rrd footer;
        returns None, or a one-line reason why not everything could be sent (a viewer that
        never answered, for example) — closing never raises."""
        problem = None
        try:
            self.stream.flush(timeout_sec=timeout_s)
        except (RuntimeError, OSError, ValueError) as exc:
            problem = one_line(exc)
        finally:
            self.stream.disconnect()
        return problem

    def _steps(self, k):
        return [self.rr.TimeColumn("step", sequence=np.asarray(k, dtype=np.int64))]

    def _columns(self, entity, k, archetype, lengths=None, **components):
        cols = archetype.columns(**components)
        if lengths is not None:
            cols = cols.partition(np.asarray(lengths, dtype=np.int64))
        self.stream.send_columns(entity, indexes=self._steps(k), columns=cols)

    def log_walls(self, prefix: str, walls: np.ndarray) -> None:
        rr = self.rr
        self.stream.log(
            f"{prefix}/world/truth/walls",
            rr.LineStrips2D(np.asarray(walls), colors=[[90, 90, 90]], radii=0.02),
            static=True,
        )

    def log_run(self, prefix: str, trace: dict) -> None:
        """Log one finished run (the keys of :func:`slam.io.outputs.run_trace`)."""
        self.log_steps(prefix, trace)
        self.log_maps(prefix, trace)
        self.log_trajectories(prefix, trace)
        self.log_metrics(prefix, trace)
        self.log_bias(prefix, trace)

    def log_steps(self, prefix: str, trace: dict) -> None:
        """:meth:`log_scans` and :meth:`log_observations` of the same steps."""
        self.log_scans(prefix, trace)
        self.log_observations(prefix, trace)

    def log_scans(self, prefix: str, trace: dict) -> None:
        """The scan, the extracted lines and the robot (heading and 2σ ellipse) of the steps
        ``trace["step"]`` (one list entry per step of ``scan_points``, ``line_segments``,
        ``line_classes``; ``pose`` (K, 3), ``pose_cov`` (K, 3, 3))."""
        rr = self.rr
        steps = np.asarray(trace["step"])
        if len(steps) == 0:
            return
        scan = trace["scan_points"]
        self._columns(
            f"{prefix}/world/scan",
            steps,
            rr.Points2D,
            [len(p) for p in scan],
            positions=np.concatenate(scan).reshape(-1, 2),
            radii=np.full(sum(len(p) for p in scan), 0.015),
        )
        segs = trace["line_segments"]
        flat = np.array([seg for step in segs for seg in step]).reshape(-1, 2, 2)
        classes = np.concatenate(trace["line_classes"]).astype(int)
        self._columns(
            f"{prefix}/world/lines",
            steps,
            rr.LineStrips2D,
            [len(x) for x in segs],
            strips=flat,
            colors=LINE_COLOURS[classes],
            radii=np.full(len(flat), 0.03),
        )
        pose = np.asarray(trace["pose"]).reshape(-1, 3)
        cov = np.asarray(trace["pose_cov"]).reshape(-1, 3, 3)
        heading = 0.6 * np.column_stack((np.cos(pose[:, 2]), np.sin(pose[:, 2])))
        ones = np.ones(len(steps))
        self._columns(
            f"{prefix}/world/robot/pose",
            steps,
            rr.Arrows2D,
            ones,
            vectors=heading,
            origins=pose[:, :2],
        )
        self._columns(
            f"{prefix}/world/robot/uncertainty",
            steps,
            rr.LineStrips2D,
            ones,
            strips=ellipse_polylines(pose[:, :2], cov[:, :2, :2]),
        )

    def log_observations(self, prefix: str, trace: dict) -> None:
        """The observations of the steps ``trace["step"]`` in line space (α [deg], d) with
        their 2σ ellipses (``obs_world``, ``obs_covs``: one list entry per step)."""
        rr = self.rr
        steps = np.asarray(trace["step"])
        if len(steps) == 0:
            return
        to_deg = np.diag([np.degrees(1.0), 1.0])
        obs_lens = [len(o) for o in trace["obs_world"]]
        obs = np.array([o for step in trace["obs_world"] for o in step]).reshape(-1, 2) @ to_deg
        obs_cov = np.array([c for step in trace["obs_covs"] for c in step]).reshape(-1, 2, 2)
        self._columns(
            f"{prefix}/line_space/observations",
            steps,
            rr.Points2D,
            obs_lens,
            positions=obs,
            colors=np.tile([250, 170, 20], (len(obs), 1)),
        )
        self._columns(
            f"{prefix}/line_space/observations_2sigma",
            steps,
            rr.LineStrips2D,
            obs_lens,
            strips=ellipse_polylines(obs, to_deg @ obs_cov @ to_deg),
        )

    def log_maps(self, prefix: str, trace: dict) -> None:
        """Map snapshots at the steps ``trace["map_step"]``: each landmark's segment over its
        extent, its ±2σ band, and the landmarks in line space with 2σ ellipses; with
        ``map_closures`` (one (C, 2, 2) array of segments per snapshot) the loop closures
        found so far, each a segment between the two estimated positions it joins."""
        rr = self.rr
        map_steps = np.asarray(trace["map_step"])
        if len(map_steps) == 0:
            return
        colour = RUN_COLOURS.get(prefix.split("/")[-1], [60, 120, 230])
        to_deg = np.diag([np.degrees(1.0), 1.0])
        lens = [len(lines) for lines in trace["map_lines"]]
        lines = np.concatenate([np.reshape(x, (-1, 2)) for x in trace["map_lines"]])
        covs = np.concatenate([np.reshape(x, (-1, 2, 2)) for x in trace["map_covs"]])
        ext = np.concatenate([np.reshape(x, (-1, 2)) for x in trace["map_extents"]])
        self._columns(
            f"{prefix}/world/map/lines",
            map_steps,
            rr.LineStrips2D,
            lens,
            strips=line_segments(lines, ext),
            colors=np.tile(colour, (len(lines), 1)),
            radii=np.full(len(lines), 0.04),
        )
        self._columns(
            f"{prefix}/world/map/uncertainty",
            map_steps,
            rr.LineStrips2D,
            2 * np.asarray(lens),
            strips=band_polylines(lines, covs, ext),
            colors=np.tile([*colour, 110], (2 * len(lines), 1)),
        )
        in_deg = lines @ to_deg
        self._columns(
            f"{prefix}/line_space/landmarks",
            map_steps,
            rr.Points2D,
            lens,
            positions=in_deg,
            radii=np.full(len(lines), 0.3),
            colors=np.tile(colour, (len(lines), 1)),
        )
        self._columns(
            f"{prefix}/line_space/landmarks_2sigma",
            map_steps,
            rr.LineStrips2D,
            lens,
            strips=ellipse_polylines(in_deg, to_deg @ covs @ to_deg),
        )
        closures = trace.get("map_closures")
        if closures is not None:
            flat = np.concatenate([np.reshape(c, (-1, 2, 2)) for c in closures])
            self._columns(
                f"{prefix}/world/loop_closures",
                map_steps,
                rr.LineStrips2D,
                [len(c) for c in closures],
                strips=flat,
                colors=np.tile([220, 40, 200], (len(flat), 1)),
                radii=np.full(len(flat), 0.02),
            )

    def log_trajectories(self, prefix: str, trace: dict) -> None:
        """The trajectories ``trajectory_{estimate,truth,odometry}`` ((K, 3) or None), static:
        each call replaces what was shown."""
        colour = RUN_COLOURS.get(prefix.split("/")[-1], [60, 120, 230])
        shades = {"estimate": colour, "truth": [40, 40, 40], "odometry": [160, 160, 160]}
        for name, shade in shades.items():
            path = trace.get(f"trajectory_{name}")
            if path is not None and len(path):
                self.stream.log(
                    f"{prefix}/world/trajectory/{name}",
                    self.rr.LineStrips2D([np.asarray(path)[:, :2]], colors=[shade]),
                    static=True,
                )

    def log_metrics(self, prefix: str, trace: dict) -> None:
        """Per-step series at ``trace["step"]``: pose NEES, NIS per dof and position error
        (non-finite values left out), and the 95 % band of the pose NEES as two series."""
        rr = self.rr
        steps = np.asarray(trace["step"])
        if len(steps) == 0:
            return
        for name in ("nees_pose", "nis_per_dof", "position_error_m"):
            values = np.asarray(trace.get(name, np.full(len(steps), np.nan)), dtype=float)
            keep = np.isfinite(values)
            if keep.any():
                self._columns(
                    f"{prefix}/metrics/{name}", steps[keep], rr.Scalars, scalars=values[keep]
                )
        for label, value in zip(("low", "high"), trace["nees_band"], strict=True):
            self._columns(
                f"{prefix}/metrics/nees_band/{label}",
                steps,
                rr.Scalars,
                scalars=np.full(len(steps), value),
            )
        for label in ("low", "high"):  # the NIS band depends on each step's dof
            values = trace.get(f"nis_band_{label}")
            if values is not None:
                values = np.asarray(values, dtype=float)
                keep = np.isfinite(values)
                if keep.any():
                    self._columns(
                        f"{prefix}/metrics/nis_band/{label}",
                        steps[keep],
                        rr.Scalars,
                        scalars=values[keep],
                    )

    def log_bias(self, prefix: str, trace: dict) -> None:
        """The scanner parameters estimated as states (bias-state policy), each with ±2σ and
        its truth where known, at the steps ``trace["step"]``."""
        rr = self.rr
        steps = np.asarray(trace["step"])
        for name, values in trace.get("bias", {}).items():
            estimate, sd = np.asarray(values["estimate"]), np.asarray(values["std"])
            for label, series in (
                ("estimate", estimate),
                ("minus_2sigma", estimate - 2 * sd),
                ("plus_2sigma", estimate + 2 * sd),
            ):
                self._columns(f"{prefix}/bias/{name}/{label}", steps, rr.Scalars, scalars=series)
        self.log_bias_truth(
            prefix, steps, {n: v.get("truth") for n, v in trace.get("bias", {}).items()}
        )

    def log_bias_truth(self, prefix: str, steps, truth: dict) -> None:
        """The true scanner parameters (``{name: value or None}``) as series over ``steps``."""
        for name, value in truth.items():
            if value is not None:
                self._columns(
                    f"{prefix}/bias/{name}/truth",
                    np.asarray(steps),
                    self.rr.Scalars,
                    scalars=np.full(len(steps), value),
                )


def blueprint(prefixes: list[str], bias: bool = False):
    """One blueprint: the maps side by side, the line space, NEES of every run overlaid, NIS,
    and position errors."""
    import rerun.blueprint as rrb

    maps = rrb.Horizontal(
        *[rrb.Spatial2DView(origin=f"/{p}/world", name=f"{p} map") for p in prefixes]
    )
    line_spaces = rrb.Horizontal(
        *[
            rrb.Spatial2DView(origin=f"/{p}/line_space", name=f"{p} line space (α°, d)")
            for p in prefixes
        ]
    )
    series = rrb.Horizontal(
        rrb.TimeSeriesView(
            origin="/",
            name="pose NEES with the 95 % band",
            contents=[f"/{p}/metrics/nees_pose" for p in prefixes]
            + [f"/{prefixes[0]}/metrics/nees_band/**"],
        ),
        rrb.TimeSeriesView(
            origin="/",
            name="NIS per dof with the 95 % band",
            contents=[f"/{p}/metrics/nis_per_dof" for p in prefixes]
            + [f"/{prefixes[0]}/metrics/nis_band/**"],
        ),
        rrb.TimeSeriesView(
            origin="/",
            name="position error [m]",
            contents=[f"/{p}/metrics/position_error_m" for p in prefixes],
        ),
    )
    rows, shares = [maps, line_spaces, series], [3, 2, 2]
    if bias:
        rows.append(
            rrb.Horizontal(
                *[
                    rrb.TimeSeriesView(
                        origin="/",
                        name=f"scanner parameter {name} (estimate ± 2σ, truth)",
                        contents=[f"/{p}/bias/{name}/**" for p in prefixes],
                    )
                    for name in ("k", "w")
                ]
            )
        )
        shares.append(2)
    return rrb.Blueprint(rrb.Vertical(*rows, row_shares=shares), collapse_panels=True)
