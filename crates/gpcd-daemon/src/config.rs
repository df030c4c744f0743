//! Daemon configuration: a TOML file (see `config/daemon.toml` for every key with its
//! documentation), dotted-path overrides (`--set stream.0.deadline_ms=50`), and validation
//! with one clear error per problem before anything is started.

use gpcd_core::error::{Error, Result};
pub use gpcd_core::io::frame::WireEncoding;
use gpcd_core::io::frame::ros2::{HUMBLE_TYPE_HASH, POINTCLOUD2_TYPE_HASH, TopicKey};
use gpcd_core::io::frame::ros2_graph::{self, Qos, Reliability};
use gpcd_denoise::{FlaggedPoints, FrameMode};
use gpcd_model::registry::{self, MethodSpec};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The whole daemon configuration.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct DaemonConfig {
    /// Node identity, threads and shutdown.
    pub node: NodeConfig,
    /// The zenoh session.
    pub zenoh: ZenohConfig,
    /// Stats queryable and Prometheus endpoint.
    pub metrics: MetricsConfig,
    /// How `ros2` streams appear in the ROS 2 graph.
    pub ros: RosConfig,
    /// The streams (one per sensor), TOML `[[stream]]`.
    #[serde(rename = "stream")]
    pub streams: Vec<StreamConfig>,
}

/// `[node]`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct NodeConfig {
    /// Node name: part of the admin keys (`<admin_prefix>/<name>`, `…/stats`).
    pub name: String,
    /// Key prefix of the liveliness token and the stats queryable.
    pub admin_prefix: String,
    /// Compute (rayon) threads shared by all streams; 0 = one per core.
    pub compute_threads: usize,
    /// I/O (tokio) worker threads.
    pub io_threads: usize,
    /// Longest wait for in-flight and queued frames on SIGINT/SIGTERM, milliseconds.
    pub drain_timeout_ms: u64,
}

impl Default for NodeConfig {
    fn default() -> Self {
        NodeConfig {
            name: "gpcd".into(),
            admin_prefix: "gpcd/node".into(),
            compute_threads: 0,
            io_threads: 2,
            drain_timeout_ms: 2000,
        }
    }
}

/// zenoh session mode.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum ZenohMode {
    /// An embedded peer: nothing else to run.
    Peer,
    /// A client of a router (e.g. `rmw_zenohd` at `tcp/127.0.0.1:7447`).
    Client,
}

/// `[zenoh]`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ZenohConfig {
    /// `peer` (default) or `client`.
    pub mode: ZenohMode,
    /// Endpoints to listen on (peer mode), e.g. `tcp/127.0.0.1:7448`.
    pub listen: Vec<String>,
    /// Endpoints to connect to: other peers, or the router in client mode.
    pub connect: Vec<String>,
    /// UDP multicast scouting (off: peers are found through `connect`/`listen` only).
    pub multicast_scouting: bool,
    /// Shared-memory transport between processes on one host.
    pub shared_memory: bool,
    /// Largest message accepted from the network, bytes (zenoh default is 1 GiB).
    pub max_message_bytes: u64,
    /// Batches (64 KiB each, 1..=16) in each link's real-time TX queue: room for one
    /// fragmented frame while the TX task catches up (zenoh's default is 2).
    pub tx_queue_batches: u32,
    /// How long a `drop` publication of a single-batch message waits for queue space, µs.
    pub drop_wait_us: u64,
    /// How long a `drop` publication of a fragmented (large) message may wait in total, µs.
    pub drop_wait_fragments_us: u64,
    /// Optional zenoh JSON5 config file, loaded first; the keys above override it
    /// (`ZENOH_SESSION_CONFIG_URI` when unset).
    pub config_file: Option<PathBuf>,
    /// `key=value` pairs (JSON5 values) applied last, e.g. `scouting/multicast/enabled=true`;
    /// `ZENOH_CONFIG_OVERRIDE` (`k=v;k=v`) adds to them.
    pub overrides: Vec<String>,
}

impl Default for ZenohConfig {
    fn default() -> Self {
        ZenohConfig {
            mode: ZenohMode::Peer,
            listen: vec!["tcp/127.0.0.1:7448".into()],
            connect: Vec::new(),
            multicast_scouting: false,
            shared_memory: true,
            max_message_bytes: 256 << 20,
            tx_queue_batches: 16,
            drop_wait_us: 1000,
            drop_wait_fragments_us: 50_000,
            config_file: None,
            overrides: Vec::new(),
        }
    }
}

/// `[metrics]`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct MetricsConfig {
    /// Serve JSON stats on the zenoh queryable `<admin_prefix>/<name>/stats`.
    pub stats_queryable: bool,
    /// Address of a Prometheus text endpoint (`GET /metrics`), e.g. `127.0.0.1:9464`; empty = off.
    pub prometheus_listen: String,
    /// Seconds between `info` log lines summarising each stream; 0 = never.
    pub log_interval_s: u64,
}

impl Default for MetricsConfig {
    fn default() -> Self {
        MetricsConfig {
            stats_queryable: true,
            prometheus_listen: String::new(),
            log_interval_s: 10,
        }
    }
}

/// `[ros]`: the node `ros2` streams belong to in the ROS 2 graph (rmw_zenoh liveliness
/// tokens, [`ros2_graph`]).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RosConfig {
    /// Declare the node, subscription and publisher tokens (`ros2 node/topic list`, rviz2,
    /// rosbag2; Rolling/Lyrical publishers of PointCloud2 send only to subscriptions they see).
    pub graph: bool,
    /// ROS node name; empty = `node.name` with characters other than letters, digits and `_`
    /// replaced by `_`.
    pub node_name: String,
    /// ROS namespace of the node (`/` or `/a/b`); topics are absolute either way.
    pub namespace: String,
    /// Security enclave written in the tokens (rcl's default `/`).
    pub enclave: String,
    /// Rolling/Lyrical buffer endpoints: announce each subscription as buffer-aware taking
    /// CPU memory (`backends:cpu:`) and also subscribe to `<data key>/_buf_cpu`, where such
    /// publishers send to it. Older distros ignore the extra token part.
    pub buffer_endpoints: bool,
}

impl Default for RosConfig {
    fn default() -> Self {
        RosConfig {
            graph: true,
            node_name: String::new(),
            namespace: "/".into(),
            enclave: "/".into(),
            buffer_endpoints: true,
        }
    }
}

impl RosConfig {
    /// The ROS node name: `node_name`, or one made from the daemon's `node.name`.
    pub fn resolved_node_name(&self, daemon_node: &str) -> String {
        if self.node_name.is_empty() {
            ros2_graph::node_name_from(daemon_node)
        } else {
            self.node_name.clone()
        }
    }
}

/// Frame a tile is mapped into for the method ([`FrameMode`]).
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum FrameModeName {
    /// Whole frame to the unit sphere once.
    CloudUnitSphere,
    /// Each tile (owned + halo) to its own unit sphere.
    TileUnitSphere,
    /// Each tile centred and divided by `units_per_model_unit`.
    Metric,
}

/// What to do with a frame whose computation overran the hard limit.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum OverrunPolicy {
    /// Publish the input unchanged (counted as `overrun` and `passthrough`).
    Passthrough,
    /// Publish nothing (counted as `overrun` and `dropped`).
    Drop,
}

/// zenoh congestion control of a stream's publisher.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Congestion {
    /// Shed a frame when the link is congested (bounded latency; the default).
    Drop,
    /// Wait for the link (no loss, but a stalled subscriber delays the stream).
    Block,
}

/// `[stream.degrade]`: the degradation ladder (full schedule → step cap → fallback method).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct DegradeConfig {
    /// Adapt the schedule to the load at all.
    pub enabled: bool,
    /// Consecutive deadline-cut frames before stepping down one level.
    pub cut_frames: u32,
    /// A frame has slack when its latency is below this fraction of the deadline.
    pub slack_fraction: f64,
    /// Consecutive frames with slack before stepping up one level.
    pub slack_frames: u32,
}

impl Default for DegradeConfig {
    fn default() -> Self {
        DegradeConfig {
            enabled: true,
            cut_frames: 3,
            slack_fraction: 0.5,
            slack_frames: 20,
        }
    }
}

/// One `[[stream]]`: input → method → output with its own queue, deadline and state.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct StreamConfig {
    /// Stream name (letters, digits, `_`, `-`, `.`), used in logs, stats and metrics labels.
    pub name: String,
    /// Input: a zenoh key (native) or a ROS topic such as `/points_raw` (ros2).
    pub input: String,
    /// Output: a zenoh key (native) or a ROS topic (ros2).
    pub output: String,
    /// `native` or `ros2`.
    #[serde(default = "d_encoding")]
    pub encoding: WireEncoding,
    /// ROS domain id (ros2 only); unset = `ROS_DOMAIN_ID`, else 0.
    #[serde(default)]
    pub ros_domain: Option<u32>,
    /// Type hash published in the output key (ros2 only): a `RIHS01_…` value, or `humble`.
    #[serde(default = "d_hash")]
    pub ros_type_hash: String,
    /// QoS reliability announced for the stream's subscription and publisher (ros2 only):
    /// `best_effort` (sensor data, the default) or `reliable`.
    #[serde(default = "d_reliability")]
    pub ros_reliability: Reliability,
    /// Keep-last history depth announced with it (sensor data: 5).
    #[serde(default = "d_ros_depth")]
    pub ros_depth: u32,
    /// Method name (see `gpcd methods`); default `gpcd-scan`, the shipped learned scan model
    /// (its weights are embedded in the binary).
    #[serde(default = "d_method")]
    pub method: String,
    /// Method parameters (`k = 10`, …), passed to the method as `key=value`.
    #[serde(default)]
    pub params: BTreeMap<String, toml::Value>,
    /// Weights file for learned methods (default: the method's own).
    #[serde(default)]
    pub weights: Option<PathBuf>,
    /// Cheaper method used as the last degradation level under sustained overload.
    #[serde(default)]
    pub fallback_method: Option<String>,
    /// Parameters of the fallback method.
    #[serde(default)]
    pub fallback_params: BTreeMap<String, toml::Value>,
    /// Per-frame deadline from arrival to publication, milliseconds.
    #[serde(default = "d_deadline")]
    pub deadline_ms: f64,
    /// Part of the deadline kept for delivery after publication, milliseconds (the time from
    /// the engine deadline to publication is learned from recent frames on top of this).
    #[serde(default = "d_reserve")]
    pub reserve_ms: f64,
    /// Milliseconds before the next frame is due (period learned from arrivals) at which the
    /// compute threads start spinning, so the frame starts on awake cores; 0 = off. Costs up
    /// to `2 × warm_ahead_ms` of CPU per frame period and compute thread.
    #[serde(default)]
    pub warm_ahead_ms: f64,
    /// A computation still running at `overrun_factor × deadline` is abandoned.
    #[serde(default = "d_overrun_factor")]
    pub overrun_factor: f64,
    /// What an abandoned frame produces: `passthrough` or `drop`.
    #[serde(default = "d_overrun")]
    pub on_overrun: OverrunPolicy,
    /// Input queue depth (latest wins: a full queue drops its oldest frame).
    #[serde(default = "d_depth")]
    pub queue_depth: usize,
    /// `cloud-unit-sphere`, `tile-unit-sphere` or `metric`.
    #[serde(default = "d_frame_mode")]
    pub frame_mode: FrameModeName,
    /// Cloud units per model unit, for `frame_mode = "metric"`.
    #[serde(default)]
    pub units_per_model_unit: Option<f64>,
    /// Overrides the method's owned points per tile.
    #[serde(default)]
    pub max_owned: Option<usize>,
    /// Overrides the method's halo (fraction of the tile's largest extent).
    #[serde(default)]
    pub halo: Option<f32>,
    /// Frames with more points are refused as malformed.
    #[serde(default = "d_max_points")]
    pub max_points: u64,
    /// Publisher congestion control: `drop` (default) or `block`.
    #[serde(default = "d_congestion")]
    pub congestion_control: Congestion,
    /// Degradation ladder.
    #[serde(default)]
    pub degrade: DegradeConfig,
    /// What a point the method flagged (gpcd-scan's mixed pixels, an outlier method's
    /// outliers) becomes in the published frame: `nan` (default; x, y, z NaN, the
    /// PCL/ROS invalid-point convention: count, order and other fields kept, `is_dense`
    /// false) or `keep` (as the method left it: a mixed pixel at its input position).
    #[serde(
        default,
        deserialize_with = "de_flagged",
        serialize_with = "ser_flagged"
    )]
    pub flagged: FlaggedPoints,
}

fn de_flagged<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> std::result::Result<FlaggedPoints, D::Error> {
    let s = String::deserialize(d)?;
    s.parse().map_err(serde::de::Error::custom)
}

fn ser_flagged<S: serde::Serializer>(
    f: &FlaggedPoints,
    s: S,
) -> std::result::Result<S::Ok, S::Error> {
    s.serialize_str(f.name())
}

fn d_encoding() -> WireEncoding {
    WireEncoding::Native
}
fn d_hash() -> String {
    POINTCLOUD2_TYPE_HASH.into()
}
fn d_reliability() -> Reliability {
    Qos::SENSOR_DATA.reliability
}
fn d_ros_depth() -> u32 {
    Qos::SENSOR_DATA.depth
}
fn d_method() -> String {
    "gpcd-scan".into()
}
fn d_deadline() -> f64 {
    100.0
}
fn d_reserve() -> f64 {
    5.0
}
fn d_overrun_factor() -> f64 {
    2.0
}
fn d_overrun() -> OverrunPolicy {
    OverrunPolicy::Passthrough
}
fn d_depth() -> usize {
    1
}
fn d_frame_mode() -> FrameModeName {
    FrameModeName::TileUnitSphere
}
fn d_max_points() -> u64 {
    2_000_000
}
fn d_congestion() -> Congestion {
    Congestion::Drop
}

impl StreamConfig {
    /// A native stream with every default.
    pub fn native(name: &str, input: &str, output: &str) -> StreamConfig {
        StreamConfig {
            name: name.into(),
            input: input.into(),
            output: output.into(),
            encoding: d_encoding(),
            ros_domain: None,
            ros_type_hash: d_hash(),
            ros_reliability: d_reliability(),
            ros_depth: d_ros_depth(),
            method: d_method(),
            params: BTreeMap::new(),
            weights: None,
            fallback_method: None,
            fallback_params: BTreeMap::new(),
            deadline_ms: d_deadline(),
            reserve_ms: d_reserve(),
            warm_ahead_ms: 0.0,
            overrun_factor: d_overrun_factor(),
            on_overrun: d_overrun(),
            queue_depth: d_depth(),
            frame_mode: d_frame_mode(),
            units_per_model_unit: None,
            max_owned: None,
            halo: None,
            max_points: d_max_points(),
            congestion_control: d_congestion(),
            degrade: DegradeConfig::default(),
            flagged: FlaggedPoints::default(),
        }
    }

    /// A ROS 2 stream (topics such as `/points_raw`) with every default.
    pub fn ros2(name: &str, input_topic: &str, output_topic: &str) -> StreamConfig {
        StreamConfig {
            encoding: WireEncoding::Ros2,
            ..StreamConfig::native(name, input_topic, output_topic)
        }
    }

    /// The primary method request.
    pub fn method_spec(&self) -> MethodSpec {
        spec(&self.method, &self.params, self.weights.clone())
    }

    /// The fallback method request, if one is configured.
    pub fn fallback_spec(&self) -> Option<MethodSpec> {
        self.fallback_method
            .as_deref()
            .map(|m| spec(m, &self.fallback_params, None))
    }

    /// The engine frame mode.
    pub fn engine_frame(&self) -> FrameMode {
        match self.frame_mode {
            FrameModeName::CloudUnitSphere => FrameMode::CloudUnitSphere,
            FrameModeName::TileUnitSphere => FrameMode::TileUnitSphere,
            FrameModeName::Metric => FrameMode::Metric {
                units_per_model_unit: self.units_per_model_unit.unwrap_or(1.0),
            },
        }
    }

    /// The deadline as a duration.
    pub fn deadline(&self) -> Duration {
        Duration::from_secs_f64(self.deadline_ms / 1e3)
    }

    /// The type hash to publish with (`humble` expands to `TypeHashNotSupported`).
    pub fn type_hash(&self) -> &str {
        if self.ros_type_hash.eq_ignore_ascii_case("humble") {
            HUMBLE_TYPE_HASH
        } else {
            &self.ros_type_hash
        }
    }

    /// The ROS domain id (`ros_domain`, else 0; [`DaemonConfig::apply_environment`] fills
    /// it from `ROS_DOMAIN_ID`).
    pub fn domain(&self) -> u32 {
        self.ros_domain.unwrap_or(0)
    }

    /// The QoS the stream's graph tokens announce: volatile, keep last `ros_depth`.
    pub fn qos(&self) -> Qos {
        Qos {
            reliability: self.ros_reliability,
            depth: self.ros_depth,
            ..Qos::SENSOR_DATA
        }
    }

    /// The input and output topic keys of a ros2 stream (the output with its type hash).
    pub fn topic_keys(&self) -> Result<(TopicKey, TopicKey)> {
        Ok((
            TopicKey::pointcloud2(self.domain(), &self.input)?,
            TopicKey::pointcloud2(self.domain(), &self.output)?.with_hash(self.type_hash()),
        ))
    }

    /// `(subscribe key, publish key)` on the zenoh side.
    pub fn zenoh_keys(&self) -> Result<(String, String)> {
        match self.encoding {
            WireEncoding::Native => Ok((self.input.clone(), self.output.clone())),
            WireEncoding::Ros2 => {
                let (i, o) = self.topic_keys()?;
                Ok((i.subscribe_expr(), o.key_expr()))
            }
        }
    }
}

fn spec(
    name: &str,
    params: &BTreeMap<String, toml::Value>,
    weights: Option<PathBuf>,
) -> MethodSpec {
    MethodSpec {
        name: name.to_string(),
        weights,
        params: params
            .iter()
            .map(|(k, v)| {
                let v = match v {
                    toml::Value::String(s) => s.clone(),
                    other => other.to_string(),
                };
                (k.clone(), v)
            })
            .collect(),
    }
}

fn bad(name: impl Into<String>, reason: impl Into<String>) -> Error {
    Error::invalid(name, reason)
}

/// Checks a concrete zenoh key expression: non-empty `/`-separated chunks, no wildcards.
fn check_key(what: &str, k: &str) -> Result<()> {
    if k.is_empty() || k.starts_with('/') || k.ends_with('/') || k.contains("//") {
        return Err(bad(
            what,
            format!("{k:?} is not a zenoh key (no leading/trailing '/', no empty chunks)"),
        ));
    }
    if k.contains(['*', '$', '?', '#']) {
        return Err(bad(
            what,
            format!("{k:?} contains wildcards; each stream needs one concrete key"),
        ));
    }
    Ok(())
}

impl DaemonConfig {
    /// Reads and parses a TOML file (not yet validated).
    pub fn from_file(path: &Path) -> Result<DaemonConfig> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::from_toml(&text, &[]).map_err(|e| match e {
            Error::InvalidArgument { name, reason } => Error::InvalidArgument {
                name: format!("{} ({name})", path.display()),
                reason,
            },
            e => e,
        })
    }

    /// Parses TOML text after applying `key.path=value` overrides (not yet validated).
    /// Paths index arrays by number (`stream.0.deadline_ms`) or all elements with `*`;
    /// values are TOML (`50`, `true`, `["a"]`) or, failing that, a bare string.
    pub fn from_toml(text: &str, overrides: &[String]) -> Result<DaemonConfig> {
        let mut doc: toml::Table =
            toml::from_str(text).map_err(|e| bad("config", e.to_string().trim().to_string()))?;
        for o in overrides {
            apply_override(&mut doc, o)?;
        }
        toml::Value::Table(doc)
            .try_into()
            .map_err(|e: toml::de::Error| bad("config", e.to_string().trim().to_string()))
    }

    /// Takes what the ROS 2 / rmw_zenoh environment says where the config is silent, read
    /// through `var` (the binary passes `std::env::var`):
    /// - `ROS_DOMAIN_ID`: the domain of every ros2 stream without `ros_domain`;
    /// - `ZENOH_SESSION_CONFIG_URI`: the zenoh config file when `zenoh.config_file` is unset;
    /// - `ZENOH_CONFIG_OVERRIDE`: `key=value` pairs separated by `;`, appended to
    ///   `zenoh.overrides` (so they apply last, as in rmw_zenoh).
    ///
    /// Empty variables count as unset.
    pub fn apply_environment(&mut self, var: &dyn Fn(&str) -> Option<String>) -> Result<()> {
        let get = |k: &str| {
            var(k)
                .map(|v| v.trim().to_string())
                .filter(|v| !v.is_empty())
        };
        if let Some(d) = get("ROS_DOMAIN_ID") {
            let domain: u32 = d.parse().map_err(|_| {
                bad(
                    "ROS_DOMAIN_ID",
                    format!("{d:?} is not a domain id (0, 1, 2, …)"),
                )
            })?;
            for s in &mut self.streams {
                if s.encoding == WireEncoding::Ros2 && s.ros_domain.is_none() {
                    s.ros_domain = Some(domain);
                }
            }
        }
        if self.zenoh.config_file.is_none()
            && let Some(uri) = get("ZENOH_SESSION_CONFIG_URI")
        {
            self.zenoh.config_file = Some(PathBuf::from(uri));
        }
        if let Some(o) = get("ZENOH_CONFIG_OVERRIDE") {
            self.zenoh.overrides.extend(
                o.split(';')
                    .map(str::trim)
                    .filter(|p| !p.is_empty())
                    .map(String::from),
            );
        }
        Ok(())
    }

    /// Checks every value and builds every method once, so a bad config fails at start.
    pub fn validate(&self) -> Result<()> {
        let n = &self.node;
        if n.name.is_empty()
            || !n
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "_-.".contains(c))
        {
            return Err(bad(
                "node.name",
                format!("{:?}: use letters, digits, '_', '-', '.'", n.name),
            ));
        }
        check_key("node.admin_prefix", &n.admin_prefix)?;
        if n.io_threads == 0 || n.io_threads > 64 {
            return Err(bad("node.io_threads", "must be in 1..=64"));
        }
        if n.compute_threads > 1024 {
            return Err(bad("node.compute_threads", "must be at most 1024"));
        }
        let z = &self.zenoh;
        for e in z.listen.iter().chain(&z.connect) {
            if !e.contains('/') {
                return Err(bad(
                    "zenoh endpoint",
                    format!("{e:?} is not <proto>/<address>, e.g. tcp/127.0.0.1:7448"),
                ));
            }
            // zenoh would only say "unsupported protocol" at session open.
            if !cfg!(feature = "tls") && e.starts_with("tls/") {
                return Err(bad(
                    "zenoh endpoint",
                    format!("{e:?}: TLS needs gpcd built with `--features tls`"),
                ));
            }
        }
        if z.mode == ZenohMode::Client && z.connect.is_empty() {
            return Err(bad(
                "zenoh.connect",
                "client mode needs a router endpoint, e.g. [\"tcp/127.0.0.1:7447\"]",
            ));
        }
        if !(1..=16).contains(&z.tx_queue_batches) {
            return Err(bad("zenoh.tx_queue_batches", "must be in 1..=16"));
        }
        if z.max_message_bytes < 1024 {
            return Err(bad("zenoh.max_message_bytes", "must be at least 1024"));
        }
        for o in &z.overrides {
            if o.split_once('=').is_none_or(|(k, _)| k.trim().is_empty()) {
                return Err(bad(
                    "zenoh.overrides",
                    format!("{o:?} is not key=value, e.g. scouting/multicast/enabled=true"),
                ));
            }
        }
        let r = &self.ros;
        ros2_graph::check_absolute_name("ros.namespace", &r.namespace)?;
        ros2_graph::check_absolute_name("ros.enclave", &r.enclave)?;
        ros2_graph::check_node_name(&r.resolved_node_name(&n.name))
            .map_err(|e| bad("ros.node_name", e.to_string()))?;
        if !self.metrics.prometheus_listen.is_empty() {
            self.metrics
                .prometheus_listen
                .parse::<std::net::SocketAddr>()
                .map_err(|e| {
                    bad(
                        "metrics.prometheus_listen",
                        format!("{:?}: {e}", self.metrics.prometheus_listen),
                    )
                })?;
        }
        if self.streams.is_empty() {
            return Err(bad("stream", "no [[stream]] configured"));
        }
        let mut names = std::collections::HashSet::new();
        let mut outputs = std::collections::HashSet::new();
        let mut inputs = Vec::new();
        for (i, s) in self.streams.iter().enumerate() {
            let at = |k: &str| format!("stream[{i}].{k}");
            if s.name.is_empty()
                || !s
                    .name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || "_-.".contains(c))
            {
                return Err(bad(
                    at("name"),
                    format!("{:?}: use letters, digits, '_', '-', '.'", s.name),
                ));
            }
            if !names.insert(s.name.clone()) {
                return Err(bad(
                    at("name"),
                    format!("duplicate stream name {:?}", s.name),
                ));
            }
            let (ik, ok) = match s.encoding {
                WireEncoding::Native => {
                    check_key(&at("input"), &s.input)?;
                    check_key(&at("output"), &s.output)?;
                    s.zenoh_keys()?
                }
                WireEncoding::Ros2 => {
                    if !s.type_hash().starts_with("RIHS01_") && s.type_hash() != HUMBLE_TYPE_HASH {
                        return Err(bad(
                            at("ros_type_hash"),
                            format!("{:?}: want RIHS01_<sha256> or \"humble\"", s.ros_type_hash),
                        ));
                    }
                    if !(1..=100_000).contains(&s.ros_depth) {
                        return Err(bad(at("ros_depth"), "must be in 1..=100000"));
                    }
                    s.zenoh_keys()
                        .map_err(|e| bad(at("input/output"), e.to_string()))?
                }
            };
            if !outputs.insert(ok.clone()) {
                return Err(bad(at("output"), format!("output key {ok:?} used twice")));
            }
            inputs.push((i, ik));
            if !(s.deadline_ms.is_finite() && s.deadline_ms > 0.0 && s.deadline_ms <= 60_000.0) {
                return Err(bad(at("deadline_ms"), "must be in (0, 60000]"));
            }
            if !(s.reserve_ms.is_finite() && s.reserve_ms >= 0.0 && s.reserve_ms < s.deadline_ms) {
                return Err(bad(at("reserve_ms"), "must be in [0, deadline_ms)"));
            }
            if !(s.warm_ahead_ms.is_finite() && (0.0..=1000.0).contains(&s.warm_ahead_ms)) {
                return Err(bad(at("warm_ahead_ms"), "must be in [0, 1000]"));
            }
            if !(s.overrun_factor.is_finite() && s.overrun_factor >= 1.0) {
                return Err(bad(at("overrun_factor"), "must be at least 1"));
            }
            if s.queue_depth == 0 || s.queue_depth > 64 {
                return Err(bad(at("queue_depth"), "must be in 1..=64"));
            }
            if s.max_points == 0 || s.max_points > gpcd_core::io::frame::MAX_POINTS {
                return Err(bad(
                    at("max_points"),
                    format!("must be in 1..={}", gpcd_core::io::frame::MAX_POINTS),
                ));
            }
            match (s.frame_mode, s.units_per_model_unit) {
                (FrameModeName::Metric, None) => {
                    return Err(bad(
                        at("units_per_model_unit"),
                        "frame_mode = \"metric\" needs units_per_model_unit",
                    ));
                }
                (_, Some(u)) if !(u.is_finite() && u > 0.0) => {
                    return Err(bad(at("units_per_model_unit"), "must be positive"));
                }
                _ => {}
            }
            if s.max_owned == Some(0) {
                return Err(bad(at("max_owned"), "must be positive"));
            }
            if s.halo
                .is_some_and(|h| !(h.is_finite() && (0.0..=2.0).contains(&h)))
            {
                return Err(bad(at("halo"), "must be in [0, 2]"));
            }
            let d = &s.degrade;
            if d.cut_frames == 0 || d.slack_frames == 0 {
                return Err(bad(
                    at("degrade"),
                    "cut_frames and slack_frames must be ≥ 1",
                ));
            }
            if !(d.slack_fraction > 0.0 && d.slack_fraction < 1.0) {
                return Err(bad(at("degrade.slack_fraction"), "must be in (0, 1)"));
            }
            let no_origins = |key: &str, d: &dyn gpcd_denoise::Denoiser| {
                if d.uses_origins() {
                    Err(bad(
                        at(key),
                        format!(
                            "{} moves points along their beams from a survey trajectory \
                             (gpcd clean --trajectory); streamed frames carry no beam origins",
                            d.name()
                        ),
                    ))
                } else {
                    Ok(())
                }
            };
            let m =
                registry::build(&s.method_spec()).map_err(|e| bad(at("method"), e.to_string()))?;
            no_origins("method", m.as_ref())?;
            if let Some(f) = s.fallback_spec() {
                let m =
                    registry::build(&f).map_err(|e| bad(at("fallback_method"), e.to_string()))?;
                no_origins("fallback_method", m.as_ref())?;
            }
        }
        for (i, ik) in &inputs {
            if outputs.contains(ik) {
                return Err(bad(
                    format!("stream[{i}].input"),
                    format!("{ik:?} is also an output: the daemon would feed itself"),
                ));
            }
        }
        Ok(())
    }
}

/// Applies one `a.b.c=value` override to a TOML document.
fn apply_override(doc: &mut toml::Table, o: &str) -> Result<()> {
    let (path, raw) = o
        .split_once('=')
        .ok_or_else(|| bad("--set", format!("{o:?} is not key.path=value")))?;
    let path: Vec<&str> = path.trim().split('.').collect();
    if path.iter().any(|p| p.is_empty()) {
        return Err(bad("--set", format!("{o:?} has an empty path segment")));
    }
    let raw = raw.trim();
    let value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()));
    fn set(node: &mut toml::Value, path: &[&str], value: &toml::Value, full: &str) -> Result<()> {
        let (head, rest) = (path[0], &path[1..]);
        match node {
            toml::Value::Array(items) => {
                let targets: Vec<usize> = if head == "*" {
                    (0..items.len()).collect()
                } else {
                    let i: usize = head.parse().map_err(|_| {
                        bad("--set", format!("{full:?}: {head:?} is not an array index"))
                    })?;
                    if i >= items.len() {
                        return Err(bad(
                            "--set",
                            format!("{full:?}: index {i} but only {} entries", items.len()),
                        ));
                    }
                    vec![i]
                };
                for i in targets {
                    if rest.is_empty() {
                        items[i] = value.clone();
                    } else {
                        set(&mut items[i], rest, value, full)?;
                    }
                }
                Ok(())
            }
            toml::Value::Table(t) => {
                if rest.is_empty() {
                    t.insert(head.to_string(), value.clone());
                    return Ok(());
                }
                let child = t
                    .entry(head.to_string())
                    .or_insert_with(|| toml::Value::Table(toml::Table::new()));
                set(child, rest, value, full)
            }
            _ => Err(bad(
                "--set",
                format!("{full:?}: {head:?} is not inside a table"),
            )),
        }
    }
    let mut root = toml::Value::Table(std::mem::take(doc));
    let r = set(&mut root, &path, &value, o);
    if let toml::Value::Table(t) = root {
        *doc = t;
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    const MIN: &str = r#"
[[stream]]
name = "front"
input = "lidar/front/raw"
output = "lidar/front/denoised"
"#;

    #[test]
    fn minimal_config_gets_defaults_and_validates() {
        let c = DaemonConfig::from_toml(MIN, &[]).unwrap();
        c.validate().unwrap();
        assert_eq!(c.streams[0].deadline_ms, 100.0);
        assert_eq!(c.streams[0].queue_depth, 1);
        assert_eq!(c.zenoh.mode, ZenohMode::Peer);
        assert!(!c.zenoh.multicast_scouting);
        assert_eq!(c.zenoh.listen, vec!["tcp/127.0.0.1:7448".to_string()]);
    }

    #[test]
    fn overrides_apply_by_path_index_and_wildcard() {
        let two = format!("{MIN}\n[[stream]]\nname = \"rear\"\ninput = \"a\"\noutput = \"b\"\n");
        let c = DaemonConfig::from_toml(
            &two,
            &[
                "stream.*.deadline_ms=50".into(),
                "stream.1.method = laplacian".into(),
                "stream.1.params.k=12".into(),
                "zenoh.connect=[\"tcp/127.0.0.1:7447\"]".into(),
                "node.name=robot".into(),
            ],
        )
        .unwrap();
        c.validate().unwrap();
        assert!(c.streams.iter().all(|s| s.deadline_ms == 50.0));
        assert_eq!(
            c.streams[1].method_spec().params,
            vec![("k".into(), "12".into())]
        );
        assert_eq!(c.zenoh.connect, vec!["tcp/127.0.0.1:7447".to_string()]);
        assert_eq!(c.node.name, "robot");
        assert!(DaemonConfig::from_toml(MIN, &["stream.3.deadline_ms=1".into()]).is_err());
        assert!(DaemonConfig::from_toml(MIN, &["nonsense".into()]).is_err());
    }

    #[test]
    fn bad_configs_give_clear_errors() {
        let check = |extra: &str, needle: &str| {
            let text = format!("{MIN}{extra}");
            let err = DaemonConfig::from_toml(&text, &[])
                .and_then(|c| c.validate())
                .expect_err(extra)
                .to_string();
            assert!(err.contains(needle), "{extra:?} → {err}");
        };
        check("deadline_ms = 0\n", "deadline_ms");
        check("queue_depth = 0\n", "queue_depth");
        check("warm_ahead_ms = -1\n", "warm_ahead_ms");
        check("warm_ahead_ms = nan\n", "warm_ahead_ms");
        check("warm_ahead_ms = 5000\n", "warm_ahead_ms");
        check("method = \"nope\"\n", "unknown method");
        check("method = \"beam\"\n", "no beam origins");
        check(
            "method = \"laplacian\"\nparams = { k = \"x\" }\n",
            "laplacian.k",
        );
        check("frame_mode = \"metric\"\n", "units_per_model_unit");
        check("deadlin_ms = 5\n", "unknown field");
        check("encoding = \"xml\"\n", "unknown variant");
        check(
            "[[stream]]\nname = \"front\"\ninput = \"x\"\noutput = \"y\"\n",
            "duplicate",
        );
        check(
            "[[stream]]\nname = \"loop\"\ninput = \"lidar/front/denoised\"\noutput = \"z\"\n",
            "feed itself",
        );
        check(
            "[[stream]]\nname = \"w\"\ninput = \"lidar/*\"\noutput = \"z\"\n",
            "wildcards",
        );
        check("[zenoh]\nmode = \"client\"\n", "router endpoint");
        check("[ros]\nnamespace = \"robot\"\n", "ros.namespace");
        check("[ros]\nenclave = \"/a/\"\n", "ros.enclave");
        check("[ros]\nnode_name = \"box-1\"\n", "ros.node_name");
        check("[zenoh]\noverrides = [\"nonsense\"]\n", "zenoh.overrides");
        if !cfg!(feature = "tls") {
            check(
                "[zenoh]\nlisten = [\"tls/0.0.0.0:7447\"]\n",
                "--features tls",
            );
        }
        check(
            "[[stream]]\nname = \"r\"\ninput = \"/a\"\noutput = \"/b\"\nencoding = \"ros2\"\nros_depth = 0\n",
            "ros_depth",
        );
        check(
            "[[stream]]\nname = \"r\"\ninput = \"/a\"\noutput = \"/b\"\nencoding = \"ros2\"\nros_reliability = \"sometimes\"\n",
            "unknown variant",
        );
        check(
            "[metrics]\nprometheus_listen = \"nowhere\"\n",
            "prometheus_listen",
        );
        assert!(DaemonConfig::default().validate().is_err());
    }

    #[test]
    fn ros2_streams_build_rmw_zenoh_keys() {
        let mut s = StreamConfig::ros2("r", "/points_raw", "/points_denoised");
        let (i, o) = s.zenoh_keys().unwrap();
        assert_eq!(i, "0/points_raw/sensor_msgs::msg::dds_::PointCloud2_/*");
        assert!(o.starts_with("0/points_denoised/sensor_msgs::msg::dds_::PointCloud2_/RIHS01_"));
        s.ros_type_hash = "humble".into();
        s.ros_domain = Some(3);
        assert_eq!(
            s.zenoh_keys().unwrap().1,
            "3/points_denoised/sensor_msgs::msg::dds_::PointCloud2_/TypeHashNotSupported"
        );
    }

    #[test]
    fn the_ros_environment_fills_what_the_config_leaves_unset() {
        let two = format!(
            "{MIN}[[stream]]\nname = \"r\"\ninput = \"/a\"\noutput = \"/b\"\nencoding = \"ros2\"\n\
             [[stream]]\nname = \"s\"\ninput = \"/c\"\noutput = \"/d\"\nencoding = \"ros2\"\n\
             ros_domain = 7\n"
        );
        let env = |vars: &'static [(&'static str, &'static str)]| {
            move |k: &str| {
                vars.iter()
                    .find(|(n, _)| *n == k)
                    .map(|(_, v)| v.to_string())
            }
        };
        let mut c = DaemonConfig::from_toml(&two, &[]).unwrap();
        c.apply_environment(&env(&[
            ("ROS_DOMAIN_ID", " 42 "),
            ("ZENOH_SESSION_CONFIG_URI", "/etc/zenoh/session.json5"),
            (
                "ZENOH_CONFIG_OVERRIDE",
                "scouting/multicast/enabled=true; connect/endpoints=[\"tcp/10.0.0.1:7447\"];",
            ),
        ]))
        .unwrap();
        c.validate().unwrap();
        // The native stream has no domain; the explicit ros_domain wins over the variable.
        let domains: Vec<Option<u32>> = c.streams.iter().map(|s| s.ros_domain).collect();
        assert_eq!(domains, vec![None, Some(42), Some(7)]);
        assert!(c.streams[1].zenoh_keys().unwrap().0.starts_with("42/a/"));
        assert_eq!(
            c.zenoh.config_file.as_deref(),
            Some(Path::new("/etc/zenoh/session.json5"))
        );
        assert_eq!(
            c.zenoh.overrides,
            vec![
                "scouting/multicast/enabled=true".to_string(),
                "connect/endpoints=[\"tcp/10.0.0.1:7447\"]".to_string()
            ]
        );
        // A config file named in the config wins; unset and empty variables change nothing.
        let mut d =
            DaemonConfig::from_toml(&two, &["zenoh.config_file=\"z.json5\"".into()]).unwrap();
        d.apply_environment(&env(&[
            ("ZENOH_SESSION_CONFIG_URI", "/x"),
            ("ROS_DOMAIN_ID", ""),
        ]))
        .unwrap();
        assert_eq!(d.zenoh.config_file.as_deref(), Some(Path::new("z.json5")));
        assert_eq!(d.streams[1].domain(), 0);
        let mut e = DaemonConfig::from_toml(&two, &[]).unwrap();
        let err = e
            .apply_environment(&env(&[("ROS_DOMAIN_ID", "robot")]))
            .unwrap_err()
            .to_string();
        assert!(err.contains("ROS_DOMAIN_ID"), "{err}");
    }

    #[test]
    fn ros_graph_defaults() {
        // The default ROS node name comes from node.name.
        let c = DaemonConfig::from_toml(MIN, &["node.name=box-a.1".into()]).unwrap();
        c.validate().unwrap();
        assert_eq!(c.ros.resolved_node_name(&c.node.name), "box_a_1");
        let r = StreamConfig::ros2("r", "/a", "/b");
        assert_eq!(r.qos(), Qos::SENSOR_DATA);
    }

    #[test]
    fn the_shipped_config_file_parses_and_validates() {
        let path = Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config/daemon.toml"
        ));
        let c = DaemonConfig::from_file(path).unwrap();
        c.validate().unwrap();
        // Every key the file sets is a real key (deny_unknown_fields) and the file documents
        // every field of every section: re-serialising the defaults must not add new keys.
        let text = std::fs::read_to_string(path).unwrap();
        let documented =
            |k: &str| text.contains(&format!("{k} =")) || text.contains(&format!("# {k} ="));
        let mut full = DaemonConfig {
            streams: vec![StreamConfig {
                weights: Some("w".into()),
                fallback_method: Some("laplacian".into()),
                units_per_model_unit: Some(1.0),
                max_owned: Some(1),
                halo: Some(0.1),
                ros_domain: Some(0),
                ..StreamConfig::native("a", "b", "c")
            }],
            ..DaemonConfig::default()
        };
        full.zenoh.config_file = Some("z".into());
        let defaults = toml::Value::try_from(full).unwrap();
        fn keys(v: &toml::Value, out: &mut Vec<String>) {
            match v {
                toml::Value::Table(t) => {
                    for (k, v) in t {
                        out.push(k.clone());
                        keys(v, out);
                    }
                }
                toml::Value::Array(a) => a.iter().for_each(|v| keys(v, out)),
                _ => {}
            }
        }
        let mut all = Vec::new();
        keys(&defaults, &mut all);
        for k in all.iter().filter(|k| {
            !["stream", "node", "zenoh", "metrics", "ros", "degrade"].contains(&k.as_str())
        }) {
            assert!(documented(k), "config/daemon.toml does not document {k:?}");
        }
    }
}
