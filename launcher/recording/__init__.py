"""Recording and viewing: MCAP files, the recorder and replay, Foxglove's view, `aid spy` and
`aid plot`."""
