//! `semradiff-ros2 node --params FILE.yaml` and `semradiff-ros2 replay SEQDIR`.

use anyhow::Result;
use clap::{Parser, Subcommand};
use semradiff_ros2::dds::{Dds, Qos, ReliabilityKind};
use semradiff_ros2::params::{Params, RosArgs};
use semradiff_tools::io::bag;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

#[derive(Parser)]
#[command(
    name = "semradiff-ros2",
    version,
    about = "The semradiff ROS 2 node: radar cubes + poses -> labelled PointCloud2"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run the node until SIGINT / SIGTERM. Also takes ROS 2's
    /// `--ros-args [-p KEY:=VALUE] [--params-file FILE] [-r __node:=NAME]
    /// [-r __ns:=/NS] [--]`, as `ros2 run` and launch files pass them.
    Node {
        /// Parameter file (YAML; targets/ros2/params.yaml lists every key).
        #[arg(long, value_name = "FILE.yaml")]
        params: Option<PathBuf>,
        /// Overrides one parameter, after the file: `threads:=2`,
        /// `qos.input.depth:=4` (a dotted key, a YAML value). Repeatable.
        #[arg(short = 'p', long = "param", value_name = "KEY:=VALUE")]
        overrides: Vec<String>,
    },
    /// Publish a sequence directory's cubes and poses as the live sensor would.
    Replay {
        /// Sequence directory (`semradiff simulate`).
        seqdir: PathBuf,
        /// Frames per second (default: the sequence's rate).
        #[arg(long, value_name = "HZ")]
        rate: Option<f64>,
        /// Cube topic.
        #[arg(long, default_value = bag::CUBE_TOPIC)]
        cube_topic: String,
        /// tf topic.
        #[arg(long, default_value = bag::TF_TOPIC)]
        tf_topic: String,
        /// Reliable QoS, keep last DEPTH (default: sensor data, best effort, keep last 1).
        #[arg(long, value_name = "DEPTH")]
        reliable: Option<u32>,
        /// ROS 2 domain.
        #[arg(long, default_value_t = 0)]
        domain_id: u16,
        /// Seconds to wait for the node to subscribe.
        #[arg(long, default_value_t = 10.0)]
        wait: f64,
    },
}

fn main() -> ExitCode {
    let (own, ros_args) = RosArgs::split(std::env::args());
    let cli = Cli::parse_from(own);
    let ros_args = match ros_args {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::FAILURE;
        }
    };
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        if let Err(e) = signal_hook::flag::register(sig, Arc::clone(&stop)) {
            eprintln!("error: installing the signal handler: {e}");
            return ExitCode::FAILURE;
        }
    }
    match run(cli.cmd, ros_args, &stop) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cmd: Cmd, ros_args: RosArgs, stop: &AtomicBool) -> Result<()> {
    match cmd {
        Cmd::Node { params, mut overrides } => {
            if params.is_some() && ros_args.params_file.is_some() {
                anyhow::bail!("--params and --ros-args --params-file: give one parameter file");
            }
            overrides.extend(ros_args.overrides);
            let file = params.or(ros_args.params_file);
            let p = Params::load(file.as_deref(), &overrides)?;
            if !overrides.is_empty() {
                println!("semradiff-ros2: overrides: {}", overrides.join(" "));
            }
            let counters = semradiff_ros2::node::run(&p, stop)?;
            println!("semradiff-ros2: stopped: {}", counters.line());
        }
        Cmd::Replay { seqdir, rate, cube_topic, tf_topic, reliable, domain_id, wait } => {
            if ros_args != RosArgs::default() {
                anyhow::bail!("--ros-args: only `node` takes them");
            }
            let qos = match reliable {
                Some(depth) => Qos { reliability: ReliabilityKind::Reliable, depth: depth.max(1) },
                None => Qos::SENSOR_DATA,
            };
            let dds = Dds::new(domain_id)?;
            let wait = Duration::from_secs_f64(wait.clamp(0.0, 3600.0));
            let n = semradiff_ros2::replay::replay(&dds, &seqdir, rate, (&cube_topic, &tf_topic), qos, wait, stop)?;
            println!("replayed {n} frames");
        }
    }
    Ok(())
}
