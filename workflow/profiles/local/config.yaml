# This machine: its cores, one job per rule's threads; a failed plant does not stop the season.
cores: all
keep-going: true
rerun-incomplete: true
printshellcmds: true
show-failed-logs: true
latency-wait: 5
default-resources:
  mem_mb: 2000
