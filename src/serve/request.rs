//! The core's own request and answer: what every transport turns its wire
//! format into, and what it turns back into its wire format. Nothing here
//! is protobuf or CDR: the Zenoh endpoint converts protobuf
//! (`endpoint::wire`), the ROS 2 bridge CDR messages (`ros2`).

use super::backend::ModelVersion;
use crate::sensor::{ImageFormat, LaserScan, Pose2};
use std::time::Duration;

/// How a request ended. Each transport maps it onto its wire (the protobuf
/// `Status`, a ROS 2 Trigger's success flag and text); [`Self::code_name`]
/// is the name stats, metrics and logs count it under.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ReplyStatus {
    /// A pose was computed.
    Ok,
    /// A pose was computed, but the model is not sure of it (its
    /// uncertainty score is above the site's threshold).
    LowConfidence,
    /// Not a request (not decodable, inputs missing, ids not the key's).
    MalformedMessage,
    /// The image is not a decodable JPEG/PNG within the limits.
    UndecodableImage,
    /// The scan is not a valid scan.
    InvalidScan,
    /// This server does not serve the site.
    UnknownSite,
    /// The site has no (loadable) active model.
    NoActiveModel,
    /// A limit was reached (site queue, in-flight requests, robot rate).
    Overloaded,
    /// The request's deadline passed before inference started.
    DeadlineExceeded,
    /// A bug or a model failure on the server.
    Internal,
    /// The server is shutting down.
    ShuttingDown,
    /// The request is larger than the server accepts.
    PayloadTooLarge,
}

impl ReplyStatus {
    /// Every status.
    pub const ALL: [ReplyStatus; 12] = [
        Self::Ok,
        Self::LowConfidence,
        Self::MalformedMessage,
        Self::UndecodableImage,
        Self::InvalidScan,
        Self::UnknownSite,
        Self::NoActiveModel,
        Self::Overloaded,
        Self::DeadlineExceeded,
        Self::Internal,
        Self::ShuttingDown,
        Self::PayloadTooLarge,
    ];

    /// A stable lower-case name (`ok`, `overloaded`, ...); the same names as
    /// the protobuf `Status::code_name`.
    pub fn code_name(self) -> &'static str {
        match self {
            Self::Ok => "ok",
            Self::LowConfidence => "low_confidence",
            Self::MalformedMessage => "malformed_message",
            Self::UndecodableImage => "undecodable_image",
            Self::InvalidScan => "invalid_scan",
            Self::UnknownSite => "unknown_site",
            Self::NoActiveModel => "no_active_model",
            Self::Overloaded => "overloaded",
            Self::DeadlineExceeded => "deadline_exceeded",
            Self::Internal => "internal",
            Self::ShuttingDown => "shutting_down",
            Self::PayloadTooLarge => "payload_too_large",
        }
    }

    /// Whether the answer carries a pose (OK or LOW_CONFIDENCE).
    pub fn has_pose(self) -> bool {
        matches!(self, Self::Ok | Self::LowConfidence)
    }
}

/// Why a request is refused: its status and a human-readable reason.
#[derive(Debug, Clone, PartialEq)]
pub struct Refusal {
    pub status: ReplyStatus,
    pub message: String,
}

impl Refusal {
    pub fn new(status: ReplyStatus, message: impl Into<String>) -> Self {
        Self {
            status,
            message: message.into(),
        }
    }
}

/// An encoded camera frame as the robot sent it.
#[derive(Debug, Clone, PartialEq)]
pub struct EncodedImage {
    /// The declared format; `None`: not declared (the bytes are sniffed).
    pub format: Option<ImageFormat>,
    /// JPEG or PNG bytes.
    pub data: Vec<u8>,
}

/// One relocalization request in the core's terms, whatever carried it.
///
/// An input whose wire form the transport could not read is an `Err` with
/// its refusal: it is answered only when the site's model reads that input
/// (a model that does not read an input ignores it, whatever it holds).
#[derive(Debug, Clone)]
pub struct LocalizeRequest {
    /// Chosen by the robot, echoed in the answer.
    pub request_id: u64,
    /// The site and robot the request's body names (empty: not named); they
    /// must match the ids the transport routed it by.
    pub site_id: String,
    pub robot_id: String,
    /// The robot's capture time, nanoseconds (echoed).
    pub stamp_ns: u64,
    /// The robot's budget from receipt to reply, milliseconds; `None` or 0:
    /// the server's default.
    pub deadline_ms: Option<u32>,
    pub image: Option<Result<EncodedImage, Refusal>>,
    /// Ranges in metres, angles in radians in the robot (laser) frame.
    pub scan: Option<Result<LaserScan, Refusal>>,
}

/// A request as it came off a transport, decoded only once admitted (so that
/// a refused request costs no decoding, and limits apply in one order).
pub trait Incoming: Send {
    /// The size it had on the wire, bytes (checked against
    /// `limits.max_message_bytes`).
    fn wire_bytes(&self) -> usize;
    /// Its request id if it can be read without decoding it (0: unknown);
    /// answers to requests refused before decoding carry it.
    fn request_id(&self) -> u64;
    /// The request, or why it is not one (MALFORMED_MESSAGE).
    fn decode(self) -> Result<LocalizeRequest, Refusal>;
}

/// A request a transport has decoded already, with its size on the wire.
pub struct Decoded {
    pub request: LocalizeRequest,
    pub wire_bytes: usize,
}

impl Incoming for Decoded {
    fn wire_bytes(&self) -> usize {
        self.wire_bytes
    }
    fn request_id(&self) -> u64 {
        self.request.request_id
    }
    fn decode(self) -> Result<LocalizeRequest, Refusal> {
        Ok(self.request)
    }
}

/// The uncertainty of an answered pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AnswerSpread {
    /// Covariance of (x, y, θ) in the map frame (m², m·rad, rad²), symmetric PSD.
    pub covariance: [[f64; 3]; 3],
    /// Combined score, larger = less certain (dimensionless).
    pub score: f64,
    /// The score's percentile (0..100) among the model's calibration set.
    pub percentile: Option<f64>,
}

/// Where a request's time went on the server.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RequestTimings {
    /// Receipt to answer.
    pub total: Duration,
    /// Waiting for the site's model to load (lazy loading); zero when it was loaded.
    pub cold_start: Duration,
    /// Image decoding and preprocessing.
    pub preprocess: Duration,
    /// In the site's queue until its batch started.
    pub queue: Duration,
    /// The batch's forward pass.
    pub inference: Duration,
    /// Samples in the batch (0: no batch ran).
    pub batch_size: u32,
    /// Id of the batch, unique per server (0: no batch ran).
    pub batch_id: u64,
}

/// The core's one answer to one request.
#[derive(Debug, Clone)]
pub struct Answer {
    /// The request's id (0 when it could not be read).
    pub request_id: u64,
    /// Echo of the request's `stamp_ns` (0 when it could not be read).
    pub stamp_ns: u64,
    pub status: ReplyStatus,
    /// Why, for a refusal or LOW_CONFIDENCE; empty on OK.
    pub message: String,
    /// The pose in the site's map frame (metres, radians); only with
    /// OK / LOW_CONFIDENCE.
    pub pose: Option<Pose2>,
    /// Present when the model has an uncertainty head and a pose was answered.
    pub spread: Option<AnswerSpread>,
    /// The model version that ran (`None`: no model ran).
    pub model_version: Option<ModelVersion>,
    pub timings: RequestTimings,
}

impl Answer {
    /// An answer with nothing decided yet.
    pub(crate) fn new(request_id: u64) -> Self {
        Self {
            request_id,
            stamp_ns: 0,
            status: ReplyStatus::Internal,
            message: String::new(),
            pose: None,
            spread: None,
            model_version: None,
            timings: RequestTimings::default(),
        }
    }
}
