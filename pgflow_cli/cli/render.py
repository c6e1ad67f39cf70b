"""What the commands print: rich tables, report lines and progress bars.

Every function takes library results (a checked scene, a flight report, a
pre-flight result, mocap poses, a bench report) and returns renderables or
text; none computes physics or touches a file.  Rich is imported inside the
functions, so importing this module costs nothing at ``pgflow --help``.
"""

from __future__ import annotations

#: Columns of the bench tables when printed to a file or a pipe.
BENCH_WIDTH = 100

#: The look of every table: a rule under the header, columns two spaces apart, no edge padding, so
#: that each fits an 80-column terminal.
TABLE_STYLE = dict(title_justify="left", caption_justify="left", pad_edge=False, collapse_padding=True,
                   show_edge=False)


def _table(title: str, **options):
    from rich.box import SIMPLE_HEAD
    from rich.table import Table

    return Table(title=title, box=SIMPLE_HEAD, **{**TABLE_STYLE, **options})


def _stacked(points) -> str:
    """Points as a path, one point a line, so that a narrow column never breaks a point's tuple."""
    from pgflow_cli.scenario.load import format_point

    return " →\n".join(format_point(point) for point in points)


def ms_cell(seconds: float) -> str:
    """A step time for a table cell, in ms with three significant digits (two decimals below 10 ms)."""
    ms = 1e3 * seconds
    return f"{ms:.0f}" if ms >= 100.0 else f"{ms:.1f}" if ms >= 10.0 else f"{ms:.2f}"


def rate_cell(gflops: float) -> str:
    """A GFLOP/s rate for a table cell: two significant digits below 10, "-" for no measurement."""
    import math

    if not math.isfinite(gflops) or gflops <= 0.0:
        return "-"
    return f"{gflops:.0f}" if gflops >= 10.0 else f"{gflops:.2g}"


def progress_bar(verb: str, console):
    """The bar of a flight in progress on ``console`` (stderr), shown only on a terminal."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(TextColumn(verb + " {task.description}"), BarColumn(),
                    TextColumn("{task.completed:.1f}/{task.total:.0f} s"), TimeElapsedColumn(),
                    console=console, transient=True, disable=not console.is_terminal)


# ------------------------------------------------------------------ check

def scene_summary(scenario) -> str:
    """The headline of ``pgflow check``: name, arena, rate, speed, panel size, ground."""
    from pgflow_cli.scenario.load import format_point as xyz

    arena, guidance = scenario.arena, scenario.guidance
    return (f"[bold]{scenario.name}[/]: arena {xyz(arena.bounds[0])} to {xyz(arena.bounds[1])} m\n"
            f"{guidance.rate_hz:g} Hz, {guidance.speed:g} m/s, panel size {guidance.panel_size:g} m, "
            f"ground {'on' if guidance.ground else 'off'}")


def scene_tables(scene) -> list:
    """Rich tables of a checked scene: buildings (meshes), drones, targets; each fits 80 columns."""
    from pgflow_cli.guidance.build import setup_estimate
    from pgflow_cli.scenario import WaypointMotion, motion, standoff
    from pgflow_cli.scenario.load import format_point as xyz

    scenario = scene.scenario
    buildings = _table("buildings")
    for column, justify in (("name", "left"), ("shape", "left"), ("panels", "right"), ("closed", "center"),
                            ("vol m³", "right"), ("thin m", "right"), ("panel m", "right"), ("merged", "left")):
        buildings.add_column(column, justify=justify, overflow="fold")
    for mesh in scene.meshes:
        panel = f"{mesh.panel_size:.3g}"
        if mesh.panel_size < scenario.guidance.panel_size:
            panel = f"[yellow]{panel}[/] (< {scenario.guidance.panel_size:g})"
        buildings.add_row(mesh.names[0], " + ".join(mesh.shapes), str(len(mesh.mesh.faces)),
                          "yes" if mesh.mesh.is_watertight else "[red]no[/]", f"{mesh.mesh.volume:.3f}",
                          f"{mesh.min_thickness:.3g}", panel, ", ".join(mesh.names[1:]) or "-")
    guidance_panels = scene.guidance_panels
    sizes = sorted({round(mesh.panel_size, 3) for mesh in scene.guidance_meshes}) or [0.0]
    setup_s, setup_bytes = setup_estimate(guidance_panels, scene.guidance_bodies)
    flow_panel = f"{sizes[0]:g}" if len(sizes) == 1 else f"{sizes[0]:g} to {sizes[-1]:g}"
    buildings.caption = (f"closed: the mesh is watertight; thin: its thinnest part; merged: the buildings "
                         f"joined into it. {sum(len(mesh.mesh.faces) for mesh in scene.meshes)} panels in all; "
                         f"guidance solves {guidance_panels} panels of the bodies grown by {standoff(scenario):g} m "
                         f"(panel size {flow_panel} m); its set-up takes about {setup_s:.0f} s and "
                         f"{setup_bytes / 2**20:.0f} MiB cold (an estimate for a 2-core machine)")

    drones = _table("drones")
    for column in ("name", "start", "goals / follow", "radius m", "tello", "body"):
        # a point never breaks across lines: the goals are stacked one a line instead
        drones.add_column(column, no_wrap=column in ("start", "goals / follow"), overflow="fold")
    for drone in scenario.drones:
        mission = _stacked(drone.goals) if drone.goals else f"follows {drone.follow}"
        drones.add_row(drone.name, xyz(drone.start), mission, f"{drone.radius:g}",
                       drone.tello.ip if drone.tello else "-",
                       "-" if drone.rigid_body is None else str(drone.rigid_body))

    targets = _table("targets")
    for column in ("name", "kind", "path / start", "speed m/s", "details"):
        targets.add_column(column, no_wrap=column == "path / start", overflow="fold")
    for target in scenario.targets:
        moves = motion(target)
        kind = target.kind if moves is target else f"rigid_body {target.rigid_body} (sim: {moves.kind})"
        if isinstance(moves, WaypointMotion):
            targets.add_row(target.name, kind, _stacked(moves.points), f"{moves.speed:g}",
                            "loops" if moves.loop else "once")
        else:
            targets.add_row(target.name, kind, xyz(moves.start), f"{moves.speed:g}",
                            f"seed {moves.seed}, new heading every {moves.hold_s:g} s")
    return [table for table, rows in ((buildings, scene.meshes), (drones, scenario.drones),
                                      (targets, scenario.targets)) if rows]


# ------------------------------------------------------------------ sim, replay

def report_tables(report) -> list:
    """The flight report (shared by sim, replay and fly): a table per drone and a verdict line."""
    table = _table(f"flight report: {report.ticks} ticks, {report.t_end_s:.2f} s",
                    caption="goals: reached/total, or the target followed and the distance to it at the end; "
                           "done: landed (goals) or done at a stopped target; sep: least distance to another "
                           "drone; clear: least clearance to a building; coll: collisions (drone, building, "
                           "ground); breach: geofence breaches; stall: no progress to the goal for "
                           "guidance.stall_s ('stalled' events)")
    for column, justify in (("drone", "left"), ("goals", "left"), ("done s", "right"), ("path m", "right"),
                            ("sep m", "right"), ("to", "left"), ("clear m", "right"),
                            ("coll", "right"), ("breach", "right"), ("stall", "right")):
        table.add_column(column, justify=justify, no_wrap=column == "goals", overflow="fold")
    for d in report.drones:
        if d.follow is None:
            goals = f"{d.goals_reached}/{d.goals_total}"
        else:
            goals = f"{d.follow} {d.target_distance_m:.2f}"
        table.add_row(d.name, goals if d.finished else f"[red]{goals}[/]",
                      "-" if d.finish_time_s is None else f"{d.finish_time_s:.2f}", f"{d.path_length_m:.2f}",
                      "-" if d.nearest is None else f"{d.min_separation_m:.3f}", d.nearest or "-",
                      "-" if d.min_clearance_m == float("inf") else f"{d.min_clearance_m:.3f}",
                      f"[red]{d.collisions}[/]" if d.collisions else "0",
                      f"[red]{d.breaches}[/]" if d.breaches else "0",
                      f"[yellow]{d.stalls}[/]" if d.stalls else "0")
    if report.success:
        verdict = "[green]flight OK[/]: every drone finished, no collision, no geofence breach"
    else:
        unfinished = [d.name for d in report.drones if not d.finished]
        hit = [d.name for d in report.drones if d.collisions or d.breaches]
        reasons = ([f"not finished: {', '.join(unfinished)}"] if unfinished else []) + \
                  ([f"collision or breach: {', '.join(hit)}"] if hit else [])
        verdict = "[red]flight FAILED[/]: " + "; ".join(reasons or ["no complete tick in the log"])
    return [table, verdict]


def sim_timing(result, rate_hz: float, whole_s: float, realtime: bool) -> str:
    """How fast ``pgflow sim`` ran: the loop's ticks against real time, and the whole command's."""
    timing, ticks = result.timing, result.ticks
    flown = ticks / rate_hz                     # simulated seconds
    return (f"loop: {ticks} ticks, {1e3 * timing.total() / ticks:.2f} ms each (guidance "
            f"{1e3 * timing.guidance / ticks:.2f}, rest {1e3 * (timing.total() - timing.guidance) / ticks:.2f}), "
            f"{timing.total():.2f} s: {flown / max(timing.total(), 1e-9):.0f}x real time; with loading, "
            f"set-up, log and report {whole_s:.2f} s: {flown / whole_s:.0f}x"
            + (f", {timing.overruns} overruns" if realtime else ""))


def resimulation(result) -> str:
    """The line of ``replay --resimulate``: how many commands agree, and the largest difference."""
    where = "" if result.drone is None else f" ({result.drone} at t = {result.at_t_s:.3f} s)"
    return (f"resimulated {result.commands_compared} guided commands: largest difference "
            f"{result.max_difference_mps:.3e} m/s{where}")


# ------------------------------------------------------------------ fly, mocap

def plan_table(scenario, pre):
    """The flight plan shown before take-off: what pre-flight measured, per drone."""
    import math

    from pgflow_cli.scenario.load import format_point as xyz

    table = _table(f"flight plan: {scenario.name}, {len(scenario.drones)} drones",
                   caption="bat: battery; body: rigid body; off: horizontal distance from the scenario's start; "
                           "Hz: mocap samples per second; goals: how many, or the target followed")
    for column, justify in (("drone", "left"), ("tello", "left"), ("bat %", "right"), ("body", "right"),
                            ("mocap at m", "left"), ("off m", "right"), ("Hz", "right"), ("goals", "left")):
        table.add_column(column, justify=justify, no_wrap=column == "mocap at m", overflow="fold")
    for i, drone in enumerate(scenario.drones):
        position = pre.mocap.positions[i]
        offset = math.hypot(position[0] - drone.start[0], position[1] - drone.start[1])
        mission = str(len(drone.goals)) if drone.goals else f"→ {drone.follow}"
        battery = pre.batteries.get(drone.name)
        table.add_row(drone.name, drone.tello.ip, "-" if battery is None else str(battery), str(drone.rigid_body),
                      xyz(position.round(2)), f"{offset:.2f}", f"{pre.mocap.rates_hz[i]:.0f}", mission)
    return table


def preflight_summary(plan, pre, duration_s: float | None) -> str:
    """The line under the flight plan: the mocap server, its frame rate, the geofence margin, the flight time."""
    return (f"mocap: {pre.server.app_name} {'.'.join(map(str, pre.server.app_version))}, NatNet "
            f"{'.'.join(map(str, pre.server.natnet_version[:2]))}, {pre.frame_rate_hz:.0f} frames/s; "
            f"geofence margin {plan.fly.geofence_margin_m:g} m; flight time "
            f"{plan.fly.duration_s if duration_s is None else duration_s:g} s")


def fly_loop_summary(summary: dict) -> str:
    """How the flight's loop kept time: its rate, overruns, and the rc and mocap rates per drone."""
    s = summary
    rc = ", ".join(f"{name} {rate:.1f}" for name, rate in s["rc_rate_hz"].items() if rate is not None)
    seen = ", ".join(f"{name} {rate:.0f}" for name, rate in s["mocap_rate_hz_mean"].items() if rate is not None)
    loop_rate = "-" if s["loop_rate_hz"] is None else f"{s['loop_rate_hz']:.2f}"
    return (f"loop {loop_rate} Hz of {s['rate_hz']:g} ({s['ticks']} ticks, {s['overruns']} overruns, "
            f"worst {s['late_max_ms']:.1f} ms late); rc Hz: {rc or '-'}; mocap Hz: {seen or '-'}")


def mocap_rows(latest, names: dict) -> list[dict]:
    """`pgflow mocap --json` entries, sorted by id (ENU, latest valid sample; null where never tracked)."""
    import math

    def finite(values) -> list | None:
        values = [float(v) for v in values]
        return values if all(math.isfinite(v) for v in values) else None

    return [{"id": body, "name": pose.name or names.get(body, ""), "frames": pose.frames,
             "rate_hz": round(pose.rate_hz, 3), "tracked": bool(pose.tracking_valid),
             "position": finite(pose.position_enu), "quaternion": finite(pose.quaternion_enu)}
            for body, pose in sorted(latest.items())]


def mocap_table(rows: list[dict], drones: dict, title: str):
    """The live table of ``pgflow mocap``: one row per rigid body (ENU metres, yaw CCW from east)."""
    import math

    from pgflow_cli.natnet.frames import yaw_from_quaternion

    table = _table(title)
    for column, justify in (("id", "right"), ("name", "left"), ("drone", "left"), ("x m", "right"), ("y m", "right"),
                            ("z m", "right"), ("yaw °", "right"), ("tracked", "center"), ("Hz", "right"),
                            ("frames", "right")):
        table.add_column(column, justify=justify, overflow="fold")
    for row in rows:
        p, q = row["position"], row["quaternion"]
        xyz_m = [f"{v:.3f}" for v in p] if p else ["-"] * 3
        yaw = "-"
        if q:
            yaw = f"{math.degrees(float(yaw_from_quaternion(q))):.1f}"
        table.add_row(str(row["id"]), row["name"], drones.get(row["id"], "-"), *xyz_m, yaw,
                      "yes" if row["tracked"] else "[red]no[/]", f"{row['rate_hz']:.0f}", str(row["frames"]))
    return table


# ------------------------------------------------------------------ bench

def bench_tables(report) -> list:
    """Rich renderables of a bench report: the machine, the drones x buildings cases, the scale mode."""
    machine = (f"machine: GEMM {report.gemm_size}³ {rate_cell(report.gemm_f32_gflops)} GFLOP/s float32, "
               f"{rate_cell(report.gemm_f64_gflops)} GFLOP/s float64" + (" (quick run)" if report.quick else ""))
    cases = _table("one guidance step, coupled solve vs the paper's algorithm as written",
                   caption="ms, p95: median and 95th percentile of one step (every drone's command); ref: the "
                           "reference's step (~: scaled from its first drones); max°: largest angle between the "
                           "two methods' commands; kept: A⁻ᵀ entries kept by the compression; GEMM: the "
                           "machine's float32 GFLOP/s at the solve's shape (drones, panels) @ (panels, panels); "
                           "step: 2 N n² / median, GFLOP/s" + "".join("\n" + note for note in report.notes))
    for column in ("drones", "bldgs", "panels", "ms", "p95", "ref ms", "speed", "max°", "kept", "GEMM", "step"):
        cases.add_column(column, justify="right", no_wrap=True)
    for r in report.cases:
        partial = r.reference_drones < r.drones
        angle = f"{r.max_angle_deg:.1e}".replace("e-0", "e-").replace("e+0", "e+") if r.max_angle_deg else "0"
        cases.add_row(str(r.drones), str(r.buildings), str(r.panels), ms_cell(r.median_s), ms_cell(r.p95_s),
                      ("~" if partial else "") + f"{1e3 * r.reference_s:.0f}",
                      f"{r.speedup:.0f}x", angle, f"{100 * r.kept_fraction:.0f}%",
                      rate_cell(r.gemm_gflops), rate_cell(r.step_gflops))
    tables = [machine, cases]
    if report.scale:
        scale = _table("scale mode step", caption="clusters of close buildings solved alone; each drone coupled "
                                                  "to the clusters near it or its goal, the others as dipoles")
        for column in ("drones", "bldgs", "panels", "ms", "p95", "rate Hz"):
            scale.add_column(column, justify="right")
        for r in report.scale:
            scale.add_row(str(r.drones), str(r.buildings), str(r.panels), f"{1e3 * r.median_s:.1f}",
                          f"{1e3 * r.p95_s:.1f}", f"{r.rate_hz:.1f}")
        tables.append(scale)
    if report.scale_errors:
        errors = _table("scale mode vs coupled solve",
                        caption="max°, mean°: the angle between the two commands, over every drone of the scene")
        for column in ("drones", "bldgs", "panels", "max°", "mean°"):
            errors.add_column(column, justify="right")
        for r in report.scale_errors:
            errors.add_row(str(r.drones), str(r.buildings), str(r.panels), f"{r.max_angle_deg:.3f}",
                           f"{r.mean_angle_deg:.3f}")
        tables.append(errors)
    return tables


# ------------------------------------------------------------------ sweep

def sweep_bar(console):
    """The bar of a sweep in progress on ``console`` (stderr): runs done of all, runs not clean so far, ETA."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(TextColumn("sweep {task.description}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("{task.fields[failed]} not clean"), TimeRemainingColumn(),
                    console=console, transient=True, disable=not console.is_terminal)


def sweep_table(name: str, summaries, grid_keys):
    """The table of a sweep: a row per cell (its grid values, clean rate with its 95 % interval, medians)."""
    import math

    from pgflow_cli.scenario.load import show

    def metres(value: float) -> str:
        return "-" if not math.isfinite(value) else f"{value:.2f}"

    table = _table(f"sweep {name}", caption="clean: 95 % Wilson interval; m and s: medians over the runs")
    table.add_column("cell", justify="right")
    for key in grid_keys:
        table.add_column(key, overflow="fold")
    for header in ("clean", "95 %", "refused", "goal s", "sep m", "clear m", "wall s"):
        table.add_column(header, justify="right")
    for cell in summaries:
        low, high = cell.interval
        table.add_row(str(cell.cell), *(show(cell.grid[key]) for key in grid_keys), f"{cell.clean}/{cell.runs}",
                      f"{100 * low:.0f}-{100 * high:.0f} %", str(cell.refused) if cell.refused else "",
                      metres(cell.time_to_last_goal_s).replace(".00", ".0") if math.isfinite(cell.time_to_last_goal_s)
                      else "-", metres(cell.min_separation_m), metres(cell.min_clearance_m), f"{cell.wall_s:.2f}")
    return table


def setup_table(report):
    """A rich table of a set-up bench report (pgflow_cli.bench_setup), the machine's load in its caption."""
    load = ", ".join(f"{v:.1f}" for v in report.load)
    table = _table("guidance set-up, cold (disk cache off)",
                   caption=f"s: cold set-up; MiB: peak numpy memory during it; dense s: the old dense path "
                           f"(solver exact) where it fits; warm s: read back from the disk cache; step: one step "
                           f"of every drone's command, median. Load average {load} (a shared machine)")
    for column in ("case", "panels", "solver", "s", "MiB", "dense s", "warm s", "step ms"):
        table.add_column(column, justify="left" if column == "case" else "right")

    def cell(value, scale=1.0, digits=1):
        return "-" if value is None else f"{scale * value:.{digits}f}"

    for r in report.results:
        if r.refused:
            table.add_row(r.case, f"{r.panels:,}", r.refused, "", "", "", "", "")
            continue
        table.add_row(r.case, f"{r.panels:,}", r.method, cell(r.cold_s), cell(r.peak_mib, digits=0),
                      cell(r.reference_s), cell(r.warm_s, digits=2), cell(r.step_ms))
    return table
