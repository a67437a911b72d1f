site_name: fleet-fdi
site_description: Fault detection and isolation for the distributed Kalman filters that track ships
docs_dir: docs
site_dir: site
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
nav:
  - Home: index.md
  - Running the parts: running.md
  - Zenoh and HTTP API: api.md
  - Operations: operations.md
  - Deployment: deployment.md
  - Clients and scenarios: clients.md
  - Your trackers and recorded traffic: real-traffic.md
  - The method: method.md
  - Corrections of the chapter: corrections.md
  - The simulator: simulator.md
  - Benchmarks: benchmarks.md
  - Results of the latest runs: results.md
  - Development: development.md
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
