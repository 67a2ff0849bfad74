"""The command-line programs (ctxpose-train, -evaluate, -predict, -release, -synth, -convert)."""
