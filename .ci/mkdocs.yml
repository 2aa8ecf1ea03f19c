# The documentation site: `mkdocs build --strict -f .ci/mkdocs.yml` (or `mkdocs serve -f ...`),
# with `pip install '.[docs]'`. The pages are docs/*.md; docs/measured/*.md are the results files
# that `vtms-ecu bench SUITE --write-docs docs/measured/SUITE.md` writes, included in the pages.
# A new page: docs/<name>.md and one line under `nav` below.
site_name: vtms_ecu
site_description: Virtual ECU temperature sensors on SocketCAN
docs_dir: ../docs
site_dir: ../build/site
theme:
  name: mkdocs
  navigation_depth: 3
  highlightjs: false
exclude_docs: |
  measured/
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - admonition
  - pymdownx.snippets:
      base_path:
        - !relative $docs_dir
        - !relative $config_dir/..
      check_paths: true
nav:
  - Home: index.md
  - Install: install.md
  - Test bench and HIL:
      - Running on a CAN bus: running.md
      - Watching the outputs: monitor.md
      - Deployment on a controller: deployment.md
      - Metrics: metrics.md
  - Controls developers:
      - The CAN contract: can-contract.md
      - Inputs from the vehicle's own bus: inputs.md
      - Plausibility and fallback: supervision.md
      - The uncertainty of each output: sigma.md
      - Arbitration between model and sensor: arbitration.md
      - Warm start and the state file: warm-start.md
      - Start-up, restarts and long runs: startup.md
      - Bad input, files and limits: bad-input.md
  - Thermal and calibration:
      - The model and its physics: model.md
      - Import and replay: replay.md
      - Replay results: replay-output.md
      - Calibration: calibration.md
      - Calibration on bench thermocouples: calibration-bench.md
      - Accuracy of the outputs: accuracy.md
      - Fleet scale: fleet.md
  - Reference:
      - Python API: api.md
      - Architecture: architecture.md
      - Nomenclature: nomenclature.md
      - Benchmarks: benchmarks.md
      - Tests: tests.md
