site_name: mcrl
site_description: Tabular Monte Carlo reinforcement learning (Sutton & Barto, chapter 5) and off-policy evaluation of logs
docs_dir: docs
site_dir: site
strict: true

hooks:
  - docs/_hooks/api_reference.py

exclude_docs: |
  /_hooks/
  /make_figures.py

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy

markdown_extensions:
  - admonition
  - tables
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
          paths: [src]
          options:
            show_root_heading: true
            show_source: false
            docstring_style: google
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_signature_annotations: true
            separate_signature: true
            heading_level: 3
            members_order: source
            filters: ["!^_"]

validation:
  links:
    absolute_links: relative_to_docs
    anchors: warn

not_in_nav: |
  /img/

nav:
  - Home: index.md
  - Tutorial: tutorial.md
  - Reproductions: reproductions.md
  - Troubleshooting: troubleshooting.md
  - Guide:
      - Prediction and control: algorithms.md
      - Learned agents: learned-agents.md
      - Function approximation: function-approximation.md
      - Environments: environments.md
      - Blackjack: blackjack.md
      - Racetrack: racetrack.md
      - Exact answers: exact.md
      - Policies: policies.md
      - Episode log format: log-format.md
      - Convergence diagnostics: convergence.md
      - Variance reduction: variance-reduction.md
      - Drift and reward scale: nonstationary.md
      - Run records and resuming: run-records.md
      - Scaling out: scaling.md
  - Off-policy evaluation:
      - Command line: ope-cli.md
      - Input logs: ope-input.md
      - Production logs: production-logs.md
      - Estimators and intervals: ope-estimators.md
      - Diagnostics: ope-diagnostics.md
      - Logs larger than memory: ope-scale.md
  - Reference:
      - Command line: cli.md
      - Python API: api.md
      - Architecture: architecture.md
      - Benchmarks: benchmarks.md
