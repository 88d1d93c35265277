//! The FusionLoc model family (AtLoc, PointLoc, Concat, FusionLoc) on candle.
//! One definition serves training and inference.

pub mod preprocess;
