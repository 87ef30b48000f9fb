"""Programs the tests run in processes of their own, as ``python -m tests.bluesky_scripts.NAME ARGS_JSON``.

BlueSky is a process-wide singleton, so a test that flies it runs one of these in a fresh process (conftest's
`run_script` and `run_bluesky`) and reads back the JSON the program printed on its ``RESULT`` line (`results`).
Their names have no ``test_`` prefix: pytest does not collect them, and nothing in a test's process imports a
module here that starts BlueSky (`harness` does, at import). ``plugins/`` holds BlueSky plugins that tests copy
into a workdir's plugins folder, where BlueSky looks for them.
"""
