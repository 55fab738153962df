site_name: fa
site_description: Frame Attention PPO experiments, planned, trained and reported
docs_dir: docs
strict: true
theme:
  name: mkdocs
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - fenced_code
validation:
  omitted_files: warn
  not_found: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Using fa:
      - Commands: commands.md
      - Curriculum specs: specs.md
      - Watching a run: watching.md
      - Reports and claims: reports.md
      - Clusters: clusters.md
  - How it works:
      - Environments, noise and frame stacking: noise.md
      - Architectures: architectures.md
      - The queue and faults: queue.md
      - Readings of the paper: readings.md
      - Performance: performance.md
      - The package's layout: layout.md
  - Results: results.md
  - Tests: tests.md
