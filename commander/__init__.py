"""The ground side of ivyswarm: the swarm commander.

Where each concern lives, and which way imports go (a module imports only from the rows
above it; ``sitl``, the emulator, imports only ``commander.dialect`` and
``commander.params``, and ``tests/test_layering.py`` holds the line):

    params.py       how a tunable is declared once: default, unit, reason, range
    dialect/        MAVLink framing and signing, PX4 modes, shared numbers, geodesy
                    (the language the link and the emulator both speak)
    obstacles.py    one class per shape: distances, kernel row, mission keys, drawing
    kernels.py      compiled (numba) kernels of the game and IVYA-C, one argument bundle
    avoid_kernels.py
                    compiled kernels of the avoider, the safety filter's rows and the blend
    formation.py    shapes -> slot offsets, virtual structure, virtual leader
    game.py         the per-tick formation game: costs, potential, Nash gap
    avoidance.py    the improved orthogonal vector field
    solvers/        the solver registry (IVYA-C, IVYA, IPSO, GA, ACO_R, APF)
    response.py     the station's model of the velocity loop: lag, or PX4's PID with drag
    cbf.py          the control-barrier-function safety filter: one QP per tick (OSQP)
    controller.py   blend, smoothing, geofence, safety filter (cbf or projection)
    prediction.py   each vehicle's state when its next setpoint acts: filter, delay bridge
    metrics.py      run metrics from true states
    arrival.py, failsafe.py
                    pure rules: when a formation has arrived; what to do with a vehicle
    mission.py      YAML -> typed Mission; its sections built from the modules' params
    tick.py         the control tick both ``sim`` and ``swarm`` fly
    sim.py          in-process lockstep simulation on ``sitl.physics``
    link/           sans-IO MAVLink station (typed events, one timer) + asyncio transport,
                    source pinning, ground-station mirror
    record.py, plot.py
                    the run directory: telemetry, events, tlog, figures
    replay.py       today's control law run again on a recorded flight
    mcap_export.py  a run directory as MCAP (Foxglove)
    swarm/          orchestration of ``swarm run``: phases, failsafes applied, display
    bench/          ``swarm bench``: scenarios -> runner (Dask) -> statistics -> report
    placement.py    where PX4 SITL instances must stand for a mission's layout
    cli.py          ``swarm``: parses arguments and calls one ``main`` per command
"""
