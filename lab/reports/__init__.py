"""Reports: export, plots and animations.  They render what the store holds."""
