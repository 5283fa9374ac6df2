# The documentation site: `make docs` builds it with --strict into site/ (CI runs it). The
# generated parts (metrics, configuration reference) come from the code at every build
# (docs/hooks/generate.py); nothing generated is committed.
site_name: qmax
site_description: Stable offline Q-learning with model-based rollout targets and their point-wise max
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  hooks/
hooks:
  - docs/hooks/generate.py
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details
validation:
  omitted_files: info  # the study reports under results/ are linked from the study pages, not in the nav
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Guides:
      - Method: method.md
      - Running: running.md
      - Analysis and the MLflow UI: analysis.md
      - Your own data: own-data.md
      - "Peers: d3rlpy": peers.md
      - Environments: environments.md
      - Extending: extending.md
      - Performance: performance.md
  - Reference:
      - Configuration: configuration.md
      - Metrics: metrics.md
  - Studies:
      - studies/index.md
      - "From logged data alone": studies/offline.md
      - "The paper's sweep": studies/paper-exact.md
      - Acrobot: studies/acrobot.md
      - Mountain car: studies/mountaincar.md
      - "Remedies of bootstrapped targets": studies/remedies.md
      - "Stable max-mode policies": studies/stability2.md
      - "Targets a policy can earn": studies/earned.md
      - "Sensitivity: K and warm start": studies/sensitivity.md
      - "Your own data, end to end": studies/userdata.md
      - Archive:
          - "Paper's sweep, first draw (superseded by the paper's sweep)": studies/paper.md
          - "Paper's sweep on generated kernels (superseded by the paper's sweep)": studies/paper-kernels.md
          - "Paper's sweep in lanes (superseded by the paper's sweep)": studies/paper-lanes.md
          - "Stability screen (superseded by stable max-mode policies)": studies/stability.md
  - Changelog: changelog.md
