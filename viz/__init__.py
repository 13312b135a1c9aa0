"""Meshcat viewer and HTML replays (installed as ``wbc_dcm.viz``). The only Meshcat code of wbc-dcm."""
