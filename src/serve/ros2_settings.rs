//! The `[ros2]` section of fusionloc.toml: which ROS 2 robots the server
//! serves over rmw_zenoh, and how (docs/ROS2.md). Plain data, validated here.

use crate::ros::rmw::AttachmentLayout;
use serde::Deserialize;

/// The ROS 2 side of the server; no robots: off.
#[derive(Debug, Clone, Deserialize, Default, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct Ros2Settings {
    /// Name of the node the server runs in each robot's namespace
    /// (`ros2 node list` shows `/<ns>/<node_name>`).
    pub node_name: Option<String>,
    pub robots: Vec<Ros2Robot>,
}

/// Which attachment layout the server writes on a robot's topics and replies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AttachmentChoice {
    /// The layout of the robot's own last publication (compact until one
    /// has arrived); service replies always use the request's layout.
    #[default]
    Auto,
    /// Jazzy 0.2.4+, Kilted, Rolling 0.6.0+, Lyrical, Humble 0.1.2+.
    Compact,
    /// Jazzy 0.2.0 to 0.2.3, Rolling up to 0.5.0, Humble 0.1.0 and 0.1.1.
    Labelled,
}

impl AttachmentChoice {
    /// The fixed layout, or `None` for auto.
    pub fn fixed(self) -> Option<AttachmentLayout> {
        match self {
            Self::Auto => None,
            Self::Compact => Some(AttachmentLayout::Compact),
            Self::Labelled => Some(AttachmentLayout::Labelled),
        }
    }
}

/// Relocalize on the robot's own when AMCL's covariance says it is lost.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct AutoRelocalize {
    /// Topic of AMCL's estimate (relative to the namespace).
    pub topic: String,
    /// Trigger when `covariance[0] + covariance[7]` (x/y variances, m²) is above this.
    pub xy_trace_above: f64,
    /// Trigger when `covariance[35]` (yaw variance, rad²) is above this.
    pub yaw_variance_above: f64,
    /// At most one automatic relocalization per this many seconds.
    pub min_interval_s: f64,
}

impl Default for AutoRelocalize {
    fn default() -> Self {
        Self {
            topic: "amcl_pose".into(),
            xy_trace_above: 1.0,
            yaw_variance_above: 0.5,
            min_interval_s: 10.0,
        }
    }
}

/// One ROS 2 robot (`[[ros2.robots]]`).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct Ros2Robot {
    /// ROS_DOMAIN_ID of the robot.
    pub domain: u32,
    /// The robot's namespace (`robot1`, `/robot1`; `/` for none).
    pub namespace: String,
    /// Site whose model relocalizes it (the map frame is the site's map).
    pub site: String,
    /// Robot id in the service's stats and logs; default: the namespace
    /// with `/` as `-` (`robot1`).
    pub robot_id: Option<String>,
    /// sensor_msgs/msg/CompressedImage topic (relative to the namespace).
    pub image_topic: String,
    /// sensor_msgs/msg/LaserScan topic (relative to the namespace).
    pub scan_topic: String,
    /// frame_id of the poses sent (AMCL's global frame).
    pub map_frame: String,
    /// Image and scan stamps may differ by at most this, milliseconds.
    pub pair_tolerance_ms: u64,
    /// A pair older than this (since it arrived) is not used, milliseconds.
    pub max_pair_age_ms: u64,
    /// The robot runs Humble: keys carry `TypeHashNotSupported`.
    pub humble: bool,
    pub attachment: AttachmentChoice,
    /// Variances (x m², y m², yaw rad²) sent when the model has no
    /// uncertainty head.
    pub default_covariance: [f64; 3],
    /// Relocalize when AMCL is lost; absent: only on a service call.
    pub auto_relocalize: Option<AutoRelocalize>,
    /// The service core's budget for one relocalization (lazy model load,
    /// preprocessing, batching, the forward pass), milliseconds: past it the
    /// call is answered `success: false` (`deadline_exceeded: ...`). The
    /// default stays under the shortest `queries_default_timeout` of any
    /// rmw_zenoh release (10 s: Jazzy 0.2.0, Humble 0.1.0), so the robot
    /// always gets the reply before its client gives up.
    pub reply_within_ms: u64,
}

/// Default of [`Ros2Robot::reply_within_ms`]: 2 s under the shortest
/// `queries_default_timeout` of an rmw_zenoh release (10 s).
pub const DEFAULT_REPLY_WITHIN_MS: u64 = 8_000;

impl Default for Ros2Robot {
    fn default() -> Self {
        Self {
            domain: 0,
            namespace: String::new(),
            site: String::new(),
            robot_id: None,
            image_topic: "camera/image_raw/compressed".into(),
            scan_topic: "scan".into(),
            map_frame: "map".into(),
            pair_tolerance_ms: 100,
            max_pair_age_ms: 2000,
            humble: false,
            attachment: AttachmentChoice::Auto,
            default_covariance: [0.25, 0.25, 0.07],
            auto_relocalize: None,
            reply_within_ms: DEFAULT_REPLY_WITHIN_MS,
        }
    }
}

impl Ros2Robot {
    /// The robot id the service counts its requests under.
    pub fn robot_id(&self) -> String {
        self.robot_id.clone().unwrap_or_else(|| {
            let t = self.namespace.trim_matches('/').replace('/', "-");
            if t.is_empty() {
                "ros2".into()
            } else {
                t
            }
        })
    }

    /// `NS=SITE` (the `--ros2-robot` flag) with every other setting at its default.
    pub fn from_flag(spec: &str, domain: u32) -> Result<Self, String> {
        let (ns, site) = spec
            .split_once('=')
            .ok_or_else(|| format!("--ros2-robot {spec:?}: expected NAMESPACE=SITE"))?;
        Ok(Self {
            domain,
            namespace: ns.to_string(),
            site: site.to_string(),
            ..Default::default()
        })
    }
}

use crate::ros::rmw::is_ros_name as ros_name_ok;

impl Ros2Settings {
    /// Rejects robots the bridge cannot serve; `Err` says which and why.
    pub fn validate(&self) -> Result<(), String> {
        let mut seen = std::collections::BTreeSet::new();
        if let Some(n) = &self.node_name {
            if !ros_name_ok(n) || n.contains('/') {
                return Err(format!("[ros2] node_name {n:?} is not a ROS node name"));
            }
        }
        for r in &self.robots {
            let what = format!("[[ros2.robots]] namespace {:?}", r.namespace);
            if r.namespace.trim_matches('/').is_empty() && r.namespace != "/" {
                return Err(format!("{what}: give a namespace (or \"/\" for none)"));
            }
            if r.namespace != "/" && !ros_name_ok(&r.namespace) {
                return Err(format!("{what}: not a ROS namespace"));
            }
            for t in [&r.image_topic, &r.scan_topic] {
                if !ros_name_ok(t) {
                    return Err(format!("{what}: topic {t:?} is not a ROS name"));
                }
            }
            if let Some(a) = &r.auto_relocalize {
                if !ros_name_ok(&a.topic) {
                    return Err(format!("{what}: topic {:?} is not a ROS name", a.topic));
                }
                if !(a.min_interval_s.is_finite() && a.min_interval_s >= 0.0) {
                    return Err(format!(
                        "{what}: auto_relocalize.min_interval_s must be >= 0"
                    ));
                }
            }
            if !(1..=600_000).contains(&r.reply_within_ms) {
                return Err(format!(
                    "{what}: reply_within_ms must be 1..=600000 (the robot's query timeout is 10 s to 600 s by release)"
                ));
            }
            if r.map_frame.is_empty() {
                return Err(format!("{what}: map_frame must not be empty"));
            }
            crate::proto::keys::validate_id(&r.site).map_err(|e| format!("{what}: site: {e}"))?;
            crate::proto::keys::validate_id(&r.robot_id())
                .map_err(|e| format!("{what}: robot id: {e}"))?;
            if r.default_covariance
                .iter()
                .any(|v| !(v.is_finite() && *v >= 0.0))
            {
                return Err(format!("{what}: default_covariance must be >= 0"));
            }
            if !seen.insert((r.domain, crate::ros::rmw::normalize_namespace(&r.namespace))) {
                return Err(format!("{what}: listed twice in domain {}", r.domain));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sample_in_ros2_md_parses_with_the_defaults() {
        #[derive(Deserialize)]
        struct File {
            ros2: Ros2Settings,
        }
        let doc = include_str!("../../docs/ROS2.md");
        let sample = doc
            .split("```toml\n")
            .nth(1)
            .and_then(|t| t.split("```").next())
            .unwrap();
        let f: File = toml::from_str(sample).unwrap();
        f.ros2.validate().unwrap();
        let r = &f.ros2.robots[0];
        let d = Ros2Robot::from_flag("robot1=set01", 0).unwrap();
        assert_eq!(r, &d, "the sample lists the defaults");
        assert_eq!(f.ros2.node_name.as_deref(), Some("fusionloc"));
    }

    #[test]
    fn the_default_reply_budget_is_under_every_releases_query_timeout() {
        use crate::ros::rmw::RmwRelease;
        for rel in [
            "humble/0.1.0",
            "jazzy/0.2.0",
            "rolling/0.3.0",
            "kilted/0.6.0",
        ] {
            let t = rel.parse::<RmwRelease>().unwrap().query_timeout();
            // 2 s left for the pairing, the sends and the robot's own side.
            assert!(
                std::time::Duration::from_millis(DEFAULT_REPLY_WITHIN_MS + 2_000) <= t,
                "{rel}: {t:?}"
            );
        }
    }

    #[test]
    fn parses_defaults_flags_and_rejects_bad_robots() {
        let s: Ros2Settings = toml::from_str(
            r#"
            [[robots]]
            namespace = "robot1"
            site = "set01"
            [[robots]]
            domain = 3
            namespace = "/fleet/r2"
            site = "set02"
            attachment = "labelled"
            humble = true
            auto_relocalize = { xy_trace_above = 2.0 }
            "#,
        )
        .unwrap();
        s.validate().unwrap();
        assert_eq!(s.robots[0].image_topic, "camera/image_raw/compressed");
        assert_eq!(s.robots[0].pair_tolerance_ms, 100);
        assert_eq!(s.robots[0].max_pair_age_ms, 2000);
        assert_eq!(s.robots[0].map_frame, "map");
        assert_eq!(s.robots[1].robot_id(), "fleet-r2");
        let a = s.robots[1].auto_relocalize.as_ref().unwrap();
        assert_eq!((a.topic.as_str(), a.xy_trace_above), ("amcl_pose", 2.0));
        assert_eq!(
            s.robots[1].attachment.fixed(),
            Some(AttachmentLayout::Labelled)
        );
        assert_eq!(
            Ros2Robot::from_flag("robot1=set01", 0).unwrap(),
            s.robots[0]
        );
        assert!(Ros2Robot::from_flag("robot1", 0).is_err());
        for bad in [
            Ros2Robot::from_flag("robot-1=set01", 0).unwrap(),
            Ros2Robot::from_flag("robot1=a/b", 0).unwrap(),
            Ros2Robot::from_flag("=set01", 0).unwrap(),
        ] {
            let s = Ros2Settings {
                robots: vec![bad],
                ..Default::default()
            };
            assert!(s.validate().is_err(), "{s:?}");
        }
        let twice = Ros2Settings {
            robots: vec![s.robots[0].clone(), s.robots[0].clone()],
            ..Default::default()
        };
        assert!(twice.validate().is_err());
        assert!(toml::from_str::<Ros2Settings>("[[robots]]\nnope = 1").is_err());
    }
}
