# Snakemake profile for a SLURM cluster (users who outgrow one machine):
#   .venv/bin/snakemake --profile profiles/slurm --config crossings=site-a,site-b
# Each stage job is submitted with sbatch; adjust partition/account to your cluster.
executor: slurm
jobs: 50
latency-wait: 60
retries: 1
rerun-incomplete: true
printshellcmds: true
default-resources:
  slurm_partition: "compute"
  slurm_account: "braking"
  runtime: 60          # minutes per job
  mem_mb: 8000
  cpus_per_task: 2
set-resources:
  detect_vehicles:
    runtime: 120
  track_vehicles:
    runtime: 120
  # one chunk of a long recording (video.chunk_s): minutes of video, bounded memory
  detect_chunk:
    runtime: 60
    mem_mb: 4000
  track_chunk:
    runtime: 60
    mem_mb: 4000
