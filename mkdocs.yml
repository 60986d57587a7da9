# The rsjax docs site: `pip install -e ".[docs]"`, then `mkdocs build --strict` (or `mkdocs serve`).
# The API reference is rendered from the docstrings by mkdocstrings, always through the public
# `rsjax` namespace (`::: rsjax.simulate`), so private module paths never appear in the pages.
# The CLI page is generated at build time from rsjax.cli.build_parser() by docs/hooks.py.
site_name: rsjax
site_description: JAX batch-analysis engine for the rolling-sphere regulator of Lee and Lin
# built output under build/ (already ignored by git)
site_dir: build/site
docs_dir: docs
strict: true
# docs/ holds the build's Python helpers too; they are not pages
exclude_docs: |
  *.py

theme:
  name: material
  # the system's fonts: no request to Google Fonts, which fails offline (a console error on every
  # page, which the browser check counts) and tells a third party who reads the docs
  font: false
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow

hooks:
  - docs/hooks.py

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts: concepts.md
  - "T(eps, r) and its statistics": settling-time.md
  - Floquet rates: floquet.md
  - Landscapes and sweeps:
      - Landscapes: landscapes.md
      - Sweep configuration: sweep-config.md
  - Gradients and tuning: gradients.md
  - Interactive explorer: explore.md
  - Notebook studies:
      - Overview: notebooks.md
      - "1. The paper": notebooks/01_paper.md
      - "2. Convergence time": notebooks/02_convergence_time.md
      - "3. Landscapes": notebooks/03_landscape.md
      - "4. Gradients and tuning": notebooks/04_gradients.md
      - "5. Exploring the gains": notebooks/05_explore.md
  - Command line: cli.md
  - Performance: performance.md
  - Reliability: reliability.md
  - Architecture: architecture.md
  - Errata: errata.md
  - API reference:
      - Overview: api/index.md
      - Engine: api/engine.md
      - Parameters and references: api/parameters.md
      - Single-trajectory kernels: api/kernels.md
      - Remark 2 coordinates: api/coordinates.md
      - "T(eps, r): settling time": api/settle.md
      - Floquet rates: api/floquet.md
      - Landscapes and sweeps: api/sweeps.md
      - Metrics, gradients, tuning: api/metrics.md
      - Interactive explorer: api/explore.md
      - Runtime: api/runtime.md

markdown_extensions:
  - admonition
  - attr_list
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          # griffe reads the worktree's sources (not an installed copy)
          paths: [.]
          options:
            show_root_heading: true
            show_root_full_path: true     # headings read rsjax.simulate, the public name
            show_source: false
            show_bases: false
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            merge_init_into_class: true
            heading_level: 2
            # the docstrings are prose with "name: meaning" lines, not Google/NumPy sections
            docstring_style: google
            filters: ["!^_"]
            # members without a docstring are not listed (a dataclass's fields are in its signature);
            # the NamedTuple pages turn this on locally, since those get no signature
            show_if_no_docstring: false
            extensions:
              - docs/griffe_plaintext.py:PlainTextDocstrings
