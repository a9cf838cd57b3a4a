site_name: balance-lab
site_description: Comparing humanoid balance controllers, after Stephens, Integral Control of Humanoid Balance (IROS 2007)
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  examples/
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            heading_level: 3
            members_order: source
            show_signature_annotations: false
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Installing and extending: install.md
  - The paper-to-code map: paper-map.md
  - Conventions: conventions.md
  - Controllers:
      - Overview: controllers/index.md
      - lqr, lqr_sat: controllers/lqr.md
      - clqr: controllers/clqr.md
      - copr: controllers/copr.md
      - copr_hip: controllers/copr_hip.md
      - tracking: controllers/tracking.md
      - nmpc: controllers/nmpc.md
      - nmpc_rt: controllers/nmpc_rt.md
      - wholebody (TALOS): controllers/wholebody.md
  - Studies:
      - The study schema: study-schema.md
      - Running studies: running.md
  - Results beside the paper: results.md
  - A second world, MuJoCo: mujoco.md
  - A humanoid, TALOS: humanoid.md
  - The bound: bound.md
  - The atlas: atlas.md
  - Robustness: robustness.md
  - Reliability: reliability.md
  - Performance: performance.md
  - Real time: realtime.md
  - How-to:
      - Add a controller variant in your repository: howto/plugin-controller.md
      - Write a study: howto/write-study.md
      - Run on a Dask cluster: howto/dask.md
      - Compare with a recording: howto/compare-recording.md
  - The house: layout.md
  - Reports from the store: layers.md
