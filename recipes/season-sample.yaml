# A two-visit season of the sample greenhouse, for `make season` (workflow/Snakefile).
# Each visit: its name, date, survey and phenotyping bags, and (synthetic visits) its truth for the
# eval steps. `synth:` says how make season makes these synthetic visits (workflow/tools/make_visits.py);
# a real season leaves it out and lists the robot's bags.
work: work/season              # everything the workflow writes goes under here
site: recipes/greenhouse.toml  # the site recipe every command gets as --config
visits:
  - name: v0
    date: "2026-05-04"
    survey: work/season-data/v0/survey.bag
    phenotyping: work/season-data/v0/phenotyping.bag
    truth: work/season-data/v0
  - name: v1
    date: "2026-05-11"
    survey: work/season-data/v1/survey.bag
    phenotyping: work/season-data/v1/phenotyping.bag
    truth: work/season-data/v1
synth:
  scene: greenhouse
  seed: 2
  lidar_columns: 180
  lidar_rate: 2.0
  speed: 1.5
  max_range: 20.0
  sample_speed: 0.6
  jpeg_quality: 80
# per-plant work, kept tiny for the sample (a lab's season raises these)
max_frames: 40        # frames per plant from extract-frames
min_views: 30         # a plant with fewer frames gets no NeRF
nerf_preset: quick
nerf_steps: 30
nerf_downscale: 2     # half-size images: the held-out renders cost a quarter
mesh_resolution: 48
texture_size: 128
gpu_per_nerf: 0       # the slurm profile asks for 1
