"""The commander's MAVLink link to its vehicles: a sans-IO core and a thin asyncio shell.

``protocol``   ``Station`` and one ``VehicleLink`` per vehicle (its system id, and on
               fleets of several MAVLink networks the network: ``vehicle_id``):
               telemetry, commands with retries, the setpoint stream, staleness;
               messages and ``now`` in, messages, events and the next deadline out. No
               I/O, no clock.
``timesync``   one vehicle's clock by MAVLink TIMESYNC: round trips, and the offset of the
               least-delayed answer (what turns time_boot_ms into the commander's time).
``events``     the typed records the station yields (``next_event()``).
``errors``     why a command was not carried out.
``params``     PX4 parameters on the wire: PARAM_VALUE decoded (bytewise integers).
``transport``  sockets (each in a MAVLink network), routing by vehicle id, the one timer
               re-armed at ``get_timer()``;
               completes awaited commands from their events.
``frames``     each vehicle's local frame mapped into the mission frame.
``urls``       connection strings (MAVSDK and pymavlink forms).
``mirror``     every vehicle's traffic copied to a ground station (QGroundControl); its
               messages dropped and counted, or passed with ``read_write``.

Imports go ``transport -> protocol -> events -> errors`` (and ``protocol -> timesync``,
``protocol -> params``); the MAVLink codec, PX4's modes, the shared numbers and geodesy
come from ``commander.dialect``, never from the emulator.
"""
