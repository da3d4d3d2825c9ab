site_name: teop-hw
site_description: Ordering multi-robot task executions with mobile agents over Eclipse Zenoh
docs_dir: docs
site_dir: teop-runs/docs-site
strict: true
exclude_docs: |
  gen/
hooks:
  - docs/gen/hooks.py
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - search.highlight
    - content.code.copy
extra_css:
  - stylesheets/extra.css
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences:
      custom_fences:
        - name: mermaid
          class: mermaid
          format: !!python/name:pymdownx.superfences.fence_code_format
nav:
  - Home: index.md
  - Lab quick start: quickstart.md
  - Operator guide: operator.md
  - Commands: cli.md
  - Site files:
      - Writing a site: site-files.md
      - Site file reference: site-reference.md
  - Event log and invariants: events.md
  - Security: security.md
  - Drivers and robots:
      - Drivers and robots: robots.md
      - The NXT build: nxt-build.md
  - Architecture:
      - Architecture: architecture.md
      - How it stays correct: design.md
  - Benches and fault drills: benches.md
  - Measured figures: measured.md
  - Development: development.md
