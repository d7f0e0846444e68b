"""Live devices: UWB nodes on serial ports or network bridges, every byte captured before it
is parsed.

`ports` reads the links (pyserial), `capture` writes and reads the raw capture files,
`mapping` says which device is which node, `protocols` turns bytes into log-format records.
Above this layer, `fgloc.pipeline.merge` orders the sources' events and cuts them into
rounds, `fgloc.pipeline.live` runs it all through the online tracker, and
`fgloc.sim.emulator` plays a simulated scenario as devices on pseudo-terminals or TCP ports.
"""
