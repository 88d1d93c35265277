//! The Zenoh endpoint's wire format: protobuf `RelocalizeRequest` bytes into
//! the core's request, its [`Answer`] into a `RelocalizeResponse`. The only
//! place of the service that knows the protobuf messages.

use crate::proto::{self, RelocalizeRequest, RelocalizeResponse, Status, Timings};
use crate::serve::request::{
    Answer, EncodedImage, Incoming, LocalizeRequest, Refusal, ReplyStatus,
};
use prost::Message;

/// A request's protobuf bytes as they arrived on a Zenoh key.
pub struct ProtoRequest<'a>(pub &'a [u8]);

impl Incoming for ProtoRequest<'_> {
    fn wire_bytes(&self) -> usize {
        self.0.len()
    }

    fn request_id(&self) -> u64 {
        proto::peek_request_id(self.0).unwrap_or(0)
    }

    fn decode(self) -> Result<LocalizeRequest, Refusal> {
        let req = RelocalizeRequest::decode(self.0).map_err(|e| {
            Refusal::new(
                ReplyStatus::MalformedMessage,
                format!("not a RelocalizeRequest: {e}"),
            )
        })?;
        Ok(request(req))
    }
}

/// The core's request of a decoded protobuf one. An image format the
/// protocol does not know and a scan whose ranges are not readable stay
/// refusals of their input (answered only if the model reads it).
fn request(req: RelocalizeRequest) -> LocalizeRequest {
    let image = req.image.map(|image| {
        let format = proto::ImageFormat::try_from(image.format).map_err(|_| {
            Refusal::new(
                ReplyStatus::MalformedMessage,
                format!("unknown image format {}", image.format),
            )
        })?;
        Ok(EncodedImage {
            format: format.to_sensor(),
            data: image.data,
        })
    });
    let scan = req.scan.map(|scan| {
        scan.to_sensor()
            .map_err(|e| Refusal::new(ReplyStatus::InvalidScan, e.to_string()))
    });
    LocalizeRequest {
        request_id: req.request_id,
        site_id: req.site_id,
        robot_id: req.robot_id,
        stamp_ns: req.stamp_ns,
        deadline_ms: req.deadline_ms,
        image,
        scan,
    }
}

/// The protobuf status of a core status.
pub fn status(s: ReplyStatus) -> Status {
    match s {
        ReplyStatus::Ok => Status::Ok,
        ReplyStatus::LowConfidence => Status::LowConfidence,
        ReplyStatus::MalformedMessage => Status::MalformedMessage,
        ReplyStatus::UndecodableImage => Status::UndecodableImage,
        ReplyStatus::InvalidScan => Status::InvalidScan,
        ReplyStatus::UnknownSite => Status::UnknownSite,
        ReplyStatus::NoActiveModel => Status::NoActiveModel,
        ReplyStatus::Overloaded => Status::Overloaded,
        ReplyStatus::DeadlineExceeded => Status::DeadlineExceeded,
        ReplyStatus::Internal => Status::Internal,
        ReplyStatus::ShuttingDown => Status::ShuttingDown,
        ReplyStatus::PayloadTooLarge => Status::PayloadTooLarge,
    }
}

fn micros(d: std::time::Duration) -> u64 {
    u64::try_from(d.as_micros()).unwrap_or(u64::MAX)
}

/// The response to a request received on `(site, robot)`'s key.
pub fn response(answer: &Answer, site: &str, robot: &str) -> RelocalizeResponse {
    let t = &answer.timings;
    let spread = answer.spread.as_ref();
    RelocalizeResponse {
        request_id: answer.request_id,
        status: status(answer.status) as i32,
        message: answer.message.clone(),
        pose: answer.pose.map(Into::into),
        model_version: answer
            .model_version
            .as_ref()
            .map(|v| v.to_string())
            .unwrap_or_default(),
        timings: Some(Timings {
            queue_us: micros(t.queue),
            preprocess_us: micros(t.preprocess),
            inference_us: micros(t.inference),
            total_us: micros(t.total),
            batch_size: t.batch_size,
            batch_id: t.batch_id,
            cold_start_us: micros(t.cold_start),
        }),
        site_id: site.to_string(),
        robot_id: robot.to_string(),
        stamp_ns: answer.stamp_ns,
        covariance: spread
            .map(|s| s.covariance.iter().flatten().copied().collect())
            .unwrap_or_default(),
        uncertainty_score: spread.map(|s| s.score),
        score_percentile: spread.and_then(|s| s.percentile),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sensor::Pose2;
    use crate::serve::request::{AnswerSpread, RequestTimings};
    use crate::serve::ModelVersion;
    use std::time::Duration;

    #[test]
    fn every_status_maps_to_its_protobuf_code_name() {
        for s in ReplyStatus::ALL {
            assert_eq!(status(s).code_name(), s.code_name());
        }
    }

    #[test]
    fn an_answer_round_trips_through_the_response() {
        let answer = Answer {
            request_id: 7,
            stamp_ns: 99,
            status: ReplyStatus::LowConfidence,
            message: "unsure".into(),
            pose: Some(Pose2::new(1.0, 2.0, 0.5)),
            spread: Some(AnswerSpread {
                covariance: [[1.0, 0.1, 0.0], [0.1, 2.0, 0.0], [0.0, 0.0, 0.3]],
                score: 0.4,
                percentile: Some(93.0),
            }),
            model_version: Some(ModelVersion::Stored(3)),
            timings: RequestTimings {
                total: Duration::from_micros(1500),
                batch_size: 2,
                batch_id: 11,
                ..Default::default()
            },
        };
        let r = response(&answer, "cafe", "r1");
        let back = RelocalizeResponse::decode(r.encode_to_vec().as_slice()).unwrap();
        assert_eq!(back.status(), Status::LowConfidence);
        assert_eq!((back.request_id, back.stamp_ns), (7, 99));
        assert_eq!(
            (back.site_id.as_str(), back.robot_id.as_str()),
            ("cafe", "r1")
        );
        assert_eq!(back.model_version, "3");
        assert_eq!(
            back.covariance,
            vec![1.0, 0.1, 0.0, 0.1, 2.0, 0.0, 0.0, 0.0, 0.3]
        );
        assert_eq!(
            (back.uncertainty_score, back.score_percentile),
            (Some(0.4), Some(93.0))
        );
        let t = back.timings.unwrap();
        assert_eq!((t.total_us, t.batch_size, t.batch_id), (1500, 2, 11));
        let p = back.pose.unwrap();
        assert_eq!((p.x, p.y, p.theta), (1.0, 2.0, 0.5));
    }

    #[test]
    fn unknown_image_format_and_unreadable_ranges_stay_refusals_of_their_input() {
        let req = RelocalizeRequest {
            request_id: 5,
            image: Some(proto::Image {
                format: 42,
                data: vec![1, 2],
            }),
            scan: Some(proto::LaserScan::default()),
            ..Default::default()
        };
        let bytes = req.encode_to_vec();
        let incoming = ProtoRequest(&bytes);
        assert_eq!(incoming.request_id(), 5);
        let r = incoming.decode().unwrap();
        let image = r.image.unwrap().unwrap_err();
        assert_eq!(image.status, ReplyStatus::MalformedMessage);
        assert!(image.message.contains("unknown image format 42"));
        assert_eq!(
            r.scan.unwrap().unwrap_err().status,
            ReplyStatus::InvalidScan
        );
        let junk = ProtoRequest(&[0xff, 0xff, 0xff]).decode().unwrap_err();
        assert_eq!(junk.status, ReplyStatus::MalformedMessage);
    }
}
