"""Live devices: UWB nodes on serial ports or network bridges, every byte captured before it
is parsed, several sources merged, replayed exactly, and a device emulator to test it all.

`ports` reads the links (pyserial), `capture` writes and reads the raw capture files,
`protocols` turns bytes into log-format records, `merge` orders the sources' events and cuts
them into rounds, `session` runs it all through the online tracker, `emulator` plays a
simulated scenario as devices on pseudo-terminals or TCP ports.
"""
