# The detectors' data in $W (sourced by vehicles.sh and vehicle-net.sh, with S and W set):
# $W/data, rendered scenes; $W/train and $W/val, links to the real frames, split by frame.
# Held out by sequence, never read here (scored by the benchmarks): KIT MunichStreet02,
# DJI-00760, the stills DJI_0019/DJI_0020 and HIT-UAV val/. The checkpoint is chosen on a
# validation split: the last frames of KIT MOS and DJI_0005, and the HIT-UAV train frames
# flown at 110 m; the rest of those trains.
for seed in 1 2 3; do
  scope synth $W/data --seed $seed --frames 150 --no-video
done
for still in DJI_0010 DJI_0012; do
  scope synth $W/data --background $S/aerial-cars/dji/stills/$still.JPG --labels $S/aerial-cars/dji/stills/$still.txt \
    --names $S/aerial-cars/aerial.names --frames 150 --no-video
done
# the splits, as links (no copies): split FOLDER NAMES-FILE FILTER-FOR-VAL TRAIN-LINKS VAL-LINKS
split() {
  mkdir -p $4 $5 && ln -sf "$(realpath $2)" $4/ && ln -sf "$(realpath $2)" $5/
  for f in $(ls $1/*.jpg $1/*.png 2>/dev/null); do
    if echo $(basename $f) | grep -qE "$3"; then to=$5; else to=$4; fi
    ln -sf "$(realpath $f)" $to/ && ln -sf "$(realpath ${f%.*}.txt)" $to/
  done
}
split $S/aerial-cars/kit-ais/MOS $S/aerial-cars/aerial.names 'MOS9[0-3]' $W/train/MOS $W/val/MOS
split $S/aerial-cars/dji/DJI_0005 $S/aerial-cars/aerial.names '020[2-4]|0187' $W/train/DJI_0005 $W/val/DJI_0005
split $S/hit-uav/train $S/hit-uav/hit-uav.names '_110_' $W/train/hit-uav $W/val/hit-uav-110m
