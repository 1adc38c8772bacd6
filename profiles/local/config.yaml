# Default local profile: resume interrupted runs, keep going on independent crossings.
cores: 2
rerun-incomplete: true
keep-going: false
printshellcmds: true
