# paper_tables recipe configuration: the paper's experiment grid (methods x suites x tasks x seeds) at a named budget.
#   python recipes/paper_tables.py                       # budget=ci: minutes on CPU
#   python recipes/paper_tables.py budget=small          # hours on CPU
#   python recipes/paper_tables.py budget=paper dry_run=true   # print the paper's grid and its env steps
#   python recipes/paper_tables.py budget.seeds=[0] "budget.methods=[mist_wm,policy_mist]" suites=[factored]   # a subset
# Each run is one `python recipes/<recipe>.py ...` process in <out>/runs/<suite>/<task>/<method>/seed<k>; a run
# whose result.json exists is reused, so a killed grid continues where it stopped (an unfinished world model
# resumes from its last checkpoint).
defaults:
  - _self_
  - budget: ci

out: paper_tables/${budget.name}   # output folder: tables.md, runs.csv, curves/*.png, runs/
dry_run: false          # true: check every run's config and print the grid and its env steps; run nothing
jobs: 1                 # runs at a time (each one process; on 2 cores, 1 is fastest per run)
stop_on_error: false    # true: stop the grid at the first failed run; false: go on, list the failures at the end
progress: true          # a progress bar over the runs
suites: null            # run only these suites of the budget, e.g. [factored] (null: all)
sequences: null         # run only these sequence settings of the budget (budget.sequences), e.g. [move]; [] none

