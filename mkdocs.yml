# Documentation site: MkDocs Material + mkdocstrings (numpy docstrings).
# Build with `mkdocs build --strict` (warnings are errors; .ci/run does it). The build needs
# no network: no web fonts, no analytics, no social cards.
site_name: pm3opt
site_description: 6-DoF Projection Marker Matching (PM3), a reference implementation
site_dir: site
docs_dir: docs
strict: true
exclude_docs: |
  *.py
  __pycache__/

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Coordinates and geometry: coordinates.md
  - The formulation: formulation.md
  - Solvers:
      - Overview: solvers.md
      - Cross-check formulations: formulations.md
      - Fast exact solver: solver-fast.md
      - Global optimality: certificate.md
  - Identification: identification.md
  - Reproduction study: reproduce.md
  - Accuracy and uncertainty: accuracy.md
  - Real data (KIM): kim.md
  - What pm3opt refuses, and why: refusals.md
  - Online mode: online.md
  - Command line: cli.md
  - Architecture: architecture.md
  - API reference:
      - api/index.md
      - Geometry: api/geometry.md
      - Problem: api/problem.md
      - Result: api/result.md
      - Solvers: api/solvers.md
      - Metrics: api/metrics.md
      - Simulation: api/simulate.md
      - Files: api/io.md
      - Errors and figures: api/misc.md
      - More modules: api/more.md

hooks:
  - docs/hooks.py

theme:
  name: material
  font: false
  features:
    - navigation.sections
    - content.code.copy

markdown_extensions:
  - admonition
  - attr_list
  - def_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          options:
            extensions:
              - !relative $config_dir/docs/griffe_comments.py
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: false
            filters: ["!^_"]
            heading_level: 2

validation:
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
