# flockmap: `make demo` and `make test` install whatever is missing, then run.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
# Open3D needs libusb/libgomp/libgl; headless snapshots (pyvista off-screen through EGL) need
# libegl1 and Mesa's DRI drivers. No code path uses Open3D's OffscreenRenderer, so no Vulkan.
SYSLIBS := libusb-1.0-0 libgomp1 libgl1 libegl1 libgl1-mesa-dri

.PHONY: all demo test bench bench-bag install syslibs clean defaults fuzz

all: test

syslibs:
	@missing=""; \
	if command -v dpkg-query >/dev/null 2>&1; then \
	  for p in $(SYSLIBS); do \
	    dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "ok installed" || missing="$$missing $$p"; \
	  done; \
	  $(PYTHON) -c "import ensurepip" 2>/dev/null || missing="$$missing python3-venv"; \
	else \
	  echo "note: not a Debian system; make sure these are installed: $(SYSLIBS)"; \
	fi; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = "0" ]; then \
	    echo "installing system libraries:$$missing"; \
	    DEBIAN_FRONTEND=noninteractive apt-get update -qq && \
	    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing >/dev/null || exit 1; \
	  else \
	    echo "missing system libraries. Run:"; \
	    echo "  sudo apt-get install -y$$missing"; \
	    exit 1; \
	  fi; \
	fi

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test,cluster]'
	touch $(STAMP)

install: syslibs $(STAMP)

demo: install
	$(VENV)/bin/flockmap demo --out results/demo

test: install
	$(PY) -m pytest -q

# Every reader against 13,500 generated inputs (make test runs a 270-input slice of the same).
fuzz: install
	FLOCKMAP_FUZZ_PROFILE=fuzz $(PY) -m pytest -q tests/test_fuzz.py

# assets/default.yaml is generated from the config's declarations (tests/test_config.py checks it).
defaults: install
	$(PY) -m flockmap.config assets/default.yaml

# Heavy comparisons, not part of the test suite: Table I (A* on the 50, 100, 150 m worlds' maps), the
# 100 m world (plain and repetitive), deskewing on the motion-distorted 100 and 150 m worlds, the
# real EuRoC IMU fused with noisy poses, the real
# KITTI scans, the simulated RGB-D room (with and without the IMU) and the real ICL-NUIM frames.
DATA ?= ../shared/data
ICL  := $(DATA)/icl_nuim_livingroom1_clean_micro
# every installed LiDAR baseline (kiss-slam is the optional extra '.[baselines]')
BASELINES ?= $(shell $(PY) -c "from flockmap.baselines import installed_baselines as i; print(','.join(i()))")
bench: install
	$(VENV)/bin/flockmap experiment fig3 --out results/bench/fig3
	$(VENV)/bin/flockmap experiment table1 --out results/bench/table1 --no-progress
	$(VENV)/bin/flockmap bench planning results/bench/table1/150m/occupancy_*.yaml --pairs results/bench/table1/table1.json \
	  --size 150 --repeats 7 --config results/bench/table1/config.yaml --out results/bench/planning150
	$(VENV)/bin/flockmap bench registration --trials 30 --out results/bench/registration
	$(VENV)/bin/flockmap bench registration --indoor --trials 8 --out results/bench/registration_indoor
	$(VENV)/bin/flockmap bench pose-graph --out results/bench/pose_graph
	$(VENV)/bin/flockmap bench sweep --out results/bench/sweep
	$(VENV)/bin/flockmap simulate --size 100 --seed 1 --out results/bench/sim100
	$(VENV)/bin/flockmap compare results/bench/sim100 --baselines $(BASELINES) --out results/bench/compare100
	@if [ -d $(DATA)/kitti_odometry_00_scans_1-10 ]; then \
	  $(VENV)/bin/flockmap compare $(DATA)/kitti_odometry_00_scans_1-10 --format kitti --baselines $(BASELINES) --out results/bench/kitti; \
	else echo "skipping KITTI: $(DATA)/kitti_odometry_00_scans_1-10 not found"; fi
	$(VENV)/bin/flockmap simulate --size 100 --seed 1 --motion-distortion --out results/bench/sim100_md --no-progress
	$(VENV)/bin/flockmap experiment deskew results/bench/sim100_md --out results/bench/deskew100
	$(VENV)/bin/flockmap simulate --size 150 --seed 1 --motion-distortion --out results/bench/sim150_md --no-progress
	$(VENV)/bin/flockmap experiment deskew results/bench/sim150_md --out results/bench/deskew150
	@if [ -d $(DATA)/euroc_V1_01_easy_micro ]; then \
	  $(VENV)/bin/flockmap experiment real-imu --imu $(DATA)/euroc_V1_01_easy_micro/mav0/imu0/data.csv \
	    --groundtruth $(DATA)/euroc_V1_01_easy_micro/groundtruth_evo/V101_gt.txt --pose-rate 10 --pose-noise 0.03 \
	    --rot-noise-deg 1.0 --seed 0 --out results/bench/real_imu; \
	else echo "skipping the real IMU: $(DATA)/euroc_V1_01_easy_micro not found"; fi
	$(VENV)/bin/flockmap simulate --size 100 --seed 7 --repetitive --out results/bench/sim100_rep --no-progress
	$(VENV)/bin/flockmap compare results/bench/sim100_rep --baselines $(BASELINES) --out results/bench/compare100_rep
	$(VENV)/bin/flockmap experiment fig8 --sizes 50,100,150 --out results/bench/fig8
	$(VENV)/bin/flockmap simulate --sensor rgbd --seed 0 --out results/bench/rgbd --no-progress
	$(VENV)/bin/flockmap compare results/bench/rgbd --out results/bench/compare_rgbd
	$(VENV)/bin/flockmap experiment imu-fusion results/bench/rgbd --out results/bench/imu_fusion_rgbd
	@if [ -d $(ICL) ]; then \
	  $(VENV)/bin/flockmap compare $(ICL) --reference $(ICL)/estimated_open3d/test_scene/trajectory.log --out results/bench/icl; \
	  $(VENV)/bin/flockmap bench rgbd --data $(ICL) --out results/bench/rgbd_odometry; \
	else echo "skipping ICL-NUIM: $(ICL) not found"; fi
	$(VENV)/bin/flockmap experiment dynamic --fractions 0,0.1,0.3 --oracle --out results/bench/dynamic
	# LiDAR throughput (issue 11): flockmap vs kiss-icp, one process, warmed up, median of 3
	$(VENV)/bin/flockmap simulate --size 100 --seed 7 --out results/bench/sim100_s7 --no-progress
	$(VENV)/bin/flockmap bench lidar results/bench/sim100_s7 --out results/bench/lidar100
	$(VENV)/bin/flockmap simulate --size 150 --seed 7 --out results/bench/sim150_s7 --no-progress
	$(VENV)/bin/flockmap bench lidar results/bench/sim150_s7 --out results/bench/lidar150
	@if [ -d $(DATA)/kitti_odometry_00_scans_1-10 ]; then \
	  $(VENV)/bin/flockmap bench lidar $(DATA)/kitti_odometry_00_scans_1-10 --format kitti --repeats 5 --warmup 3 --out results/bench/lidar_kitti; \
	else echo "skipping KITTI: not found"; fi
	@if [ -d $(DATA)/nuscenes_scene_39frames ]; then \
	  printf 'dataset:\n  default_rate_hz: 2.0\n' > results/bench/nuscenes_2hz.yaml; \
	  $(VENV)/bin/flockmap bench lidar $(DATA)/nuscenes_scene_39frames/clouds --format generic --config results/bench/nuscenes_2hz.yaml \
	    --reference $(DATA)/nuscenes_scene_39frames/poses_kitti_format.txt --repeats 3 --warmup 5 --out results/bench/lidar_nuscenes; \
	else echo "skipping nuScenes: not found"; fi
	# memory (issue 11): peak RSS of one lap against three laps of the same tour
	$(VENV)/bin/flockmap simulate --size 150 --seed 7 --laps 3 --out results/bench/sim150_s7_3laps --no-progress
	$(VENV)/bin/flockmap run results/bench/sim150_s7 --out results/bench/run150_1lap --no-progress
	$(VENV)/bin/flockmap run results/bench/sim150_s7_3laps --out results/bench/run150_3laps --no-progress
	$(VENV)/bin/python -c "import json; a, b = (json.load(open(f'results/bench/run150_{n}/report.json'))['peak_rss_mib'] for n in ('1lap', '3laps')); print(f'peak RSS: 1 lap {a:.0f} MiB, 3 laps {b:.0f} MiB, ratio {b / a:.2f} (target <= 1.3)')"
	$(MAKE) bench-bag

# Issue 11's ROS bag target: the 50 m world read as a folder and as ROS1 / ROS2 mcap bags, mapped,
# and each ATE against the simulator's ground truth (target: a bag within 1.5x the folder's).
B := results/bench/bag
bench-bag: install
	rm -rf $(B) && mkdir -p $(B)
	$(VENV)/bin/flockmap simulate --size 50 --seed 0 --out $(B)/sim50 --no-progress
	$(VENV)/bin/flockmap export-bag $(B)/sim50 $(B)/sim50.bag --no-progress
	$(VENV)/bin/flockmap export-bag $(B)/sim50 $(B)/sim50_mcap --storage mcap --no-progress
	$(VENV)/bin/flockmap run $(B)/sim50 --out $(B)/run_folder --no-progress --no-snapshot
	$(VENV)/bin/flockmap run $(B)/sim50.bag --out $(B)/run_ros1 --no-progress --no-snapshot
	$(VENV)/bin/flockmap run $(B)/sim50_mcap --out $(B)/run_mcap --no-progress --no-snapshot
	@for r in folder ros1 mcap; do printf "%-7s" $$r; $(VENV)/bin/flockmap -q evaluate $(B)/sim50/groundtruth.txt $(B)/run_$$r/trajectory_tum.txt | grep "ATE rmse"; done

clean:
	rm -rf $(VENV) results build *.egg-info
