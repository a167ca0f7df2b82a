"""Run logs in MCAP: the writer and reader, the run log layout, segments and export of in-process runs."""
