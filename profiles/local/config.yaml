# Default local profile: resume interrupted runs; stop at the first failed job (keep-going: true
# would go on with the independent crossings).
cores: 2
rerun-incomplete: true
keep-going: false
printshellcmds: true
