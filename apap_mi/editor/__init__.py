"""`apap-mi edit`: pick handles and anchors on a mesh in the browser, drag the targets, run and compare.

:mod:`~apap_mi.editor.model` is the editor's state without a user interface (picks, undo, the edit
JSON, clicks as rays), :mod:`~apap_mi.editor.settings` the run settings of the panel,
:mod:`~apap_mi.editor.jobs` the runs and their folders, :mod:`~apap_mi.editor.display` the mesh as
the browser gets it, and :mod:`~apap_mi.editor.app` the viser server that joins them. Only ``app``
imports viser.
"""
