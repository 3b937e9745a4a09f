//! The questionnaire of the paper's user study (Table II): six items, each rated
//! on a 5-point Likert scale.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Item {
    PerceivedSafety,
    Comfort,
    Predictability,
    SocialCompliance,
    SpeedAppropriateness,
    OverallSatisfaction,
}

impl Item {
    pub const ALL: [Item; 6] = [
        Item::PerceivedSafety,
        Item::Comfort,
        Item::Predictability,
        Item::SocialCompliance,
        Item::SpeedAppropriateness,
        Item::OverallSatisfaction,
    ];

    /// Stable identifier (database, CSV, form field names).
    pub fn key(self) -> &'static str {
        match self {
            Item::PerceivedSafety => "perceived_safety",
            Item::Comfort => "comfort",
            Item::Predictability => "predictability",
            Item::SocialCompliance => "social_compliance",
            Item::SpeedAppropriateness => "speed_appropriateness",
            Item::OverallSatisfaction => "overall_satisfaction",
        }
    }

    pub fn from_key(k: &str) -> Option<Item> {
        Item::ALL.into_iter().find(|i| i.key() == k)
    }

    /// The column heading of Table II.
    pub fn title(self) -> &'static str {
        match self {
            Item::PerceivedSafety => "Perceived safety",
            Item::Comfort => "Comfort / smoothness",
            Item::Predictability => "Predictability / legibility",
            Item::SocialCompliance => "Social compliance",
            Item::SpeedAppropriateness => "Appropriateness of speed",
            Item::OverallSatisfaction => "Overall satisfaction",
        }
    }

    /// The statement participants rate, agreeing or not.
    pub fn statement(self) -> &'static str {
        match self {
            Item::PerceivedSafety => "The robot's motion felt safe for the people around it.",
            Item::Comfort => "The robot moved smoothly and comfortably, without jerky motions.",
            Item::Predictability => "I could predict where the robot was going to move.",
            Item::SocialCompliance => {
                "The robot respected people's personal space and followed social conventions."
            }
            Item::SpeedAppropriateness => "The robot's speed was appropriate for the situation.",
            Item::OverallSatisfaction => "Overall, I was satisfied with how the robot navigated.",
        }
    }
}

/// The 5-point scale, 1 to 5.
pub const SCALE: [(u8, &str); 5] = [
    (1, "Strongly disagree"),
    (2, "Disagree"),
    (3, "Neither agree nor disagree"),
    (4, "Agree"),
    (5, "Strongly agree"),
];

/// Why a submitted rating is not one.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum InvalidRating {
    #[error("rating {0:?} is not a whole number from 1 to 5")]
    NotANumber(String),
    #[error("rating {0} is outside the 1-5 scale")]
    OutOfScale(u8),
}

/// A rating as a participant submits it: 1..=5 or an error saying why not.
pub fn parse_rating(s: &str) -> Result<u8, InvalidRating> {
    let v: u8 = s
        .trim()
        .parse()
        .map_err(|_| InvalidRating::NotANumber(s.to_string()))?;
    if (1..=5).contains(&v) {
        Ok(v)
    } else {
        Err(InvalidRating::OutOfScale(v))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_round_trip_and_ratings_are_checked() {
        for i in Item::ALL {
            assert_eq!(Item::from_key(i.key()), Some(i));
        }
        assert_eq!(Item::from_key("nope"), None);
        assert_eq!(parse_rating(" 4 "), Ok(4));
        assert!(
            parse_rating("6")
                .unwrap_err()
                .to_string()
                .contains("outside")
        );
        assert!(
            parse_rating("0")
                .unwrap_err()
                .to_string()
                .contains("outside")
        );
        assert!(
            parse_rating("3.5")
                .unwrap_err()
                .to_string()
                .contains("whole number")
        );
        assert!(parse_rating("").is_err());
    }
}
