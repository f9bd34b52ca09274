site_name: LAIF
site_description: Active-perception learning by demonstration on a UR5e with an eye-in-hand camera
docs_dir: docs
strict: true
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
  - pymdownx.superfences:
      custom_fences:
        - name: mermaid
          class: mermaid
          format: !!python/name:pymdownx.superfences.fence_code_format
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn
nav:
  - Home: index.md
  - Installing: install.md
  - The demo: demo.md
  - Offline studies: studies.md
  - The method: method.md
  - Architecture: architecture.md
  - Commands: commands.md
  - Services: services.md
  - Recording and Foxglove: recording.md
  - The lab: lab.md
  - Troubleshooting: troubleshooting.md
  - Benchmarks: benchmarks.md
  - Development: development.md
  - Reference:
      - Command line: reference/cli.md
      - Settings: reference/settings.md
