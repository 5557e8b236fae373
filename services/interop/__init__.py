"""Live views of the bus in the tools robotics people already use: `pf foxglove` (the Foxglove app over
the Foxglove SDK's WebSocket server) and `pf rerun` (the Rerun viewer, live or into an .rrd file).

Both are read-only client tools: they subscribe to particles, plans, goals and robot states, log in as
`viewer` (found by themselves beside a running `pf up`, `services.common.discovery`) and convert with
`services.common.foxglove_channels`, the same conversion `pf record` writes into its files.
"""
